"""Two grasp points at once: a pair chosen to cover two different regions that must move.

For two-arm shape servoing both points come from the initial and the goal cloud alone (never
the simulator's oracle), like the one-arm selectors of `control.manipulation_point`. Two
independent arg-maxes of a per-point score would put both arms on the single region that moves
most, so the pair is scored *as a pair*, with a coverage (facility-location) objective:

    F(i, j) = sum_k need_k * max(w_ik, w_jk),   w_ik = exp(-|c_i - p_k|^2 / (2 width^2))

over support points p_k of the initial cloud with a non-negative `need_k` (how much that part
must move, or the dense predictor's probability of grasping there), for candidates c_i and c_j
at least `min_separation` apart. A second point in the region the first already covers adds
little; one in another region that must move adds its whole need. The search is exact over
every pair of (at most `max_candidates`) candidates, vectorised with numpy.

Two selectors, registered by name in `PAIR_SELECTORS`:

* `pair-coverage` (`PairCoverageSelector`): needs no training; need_k is the distance of each
  initial point to the goal cloud, less the goal cloud's point spacing, smoothed over a
  neighbourhood (`motion_need`);
* `pair-predictor` (`PairPredictorSelector`): need_k is the shipped (or a given) dense
  predictor's per-point probability, on the points some candidate belongs to;
* `pair-joint` (`PairJointSelector`): no coverage; a two-arm dense predictor (two channels,
  trained on two-arm grasps) scores the pair by its joint log-probability (`best_joint_pair`).
* `pair-alternate` (`PairAlternateSelector`): `pair-coverage` for the first pair, then the two
  take turns over the re-grasps after a miss.

The two-arm episodes that grasp the pair, servo and re-grasp after a miss are in
`evaluation.episodes` (`two_arm_episode`, `servo_two_arm_with_regrasps`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from deformernet.control.config import REGRASP_RADIUS_MM
from deformernet.control.manipulation_point import (
    MPInputs,
    NoPointLeft,
    PredictorSelector,
    SelectorRequest,
    load_predictor_selector,
    shipped_predictor_checkpoint,
)
from deformernet.geometry import check_cloud
from deformernet.geometry.sampling import (
    centroid_farthest_index,
    farthest_point_sample,
    resample_order_free,
)
from deformernet.geometry.validation import check_object_cloud
from deformernet.models.grasp import check_candidates
from deformernet.models.zoo import TWO_ARM_GENERALIST, shipped_generalist
from deformernet.sim.arms import GRASP_SEPARATION

MIN_SEPARATION_MM = GRASP_SEPARATION * 1e3
"""Default least distance between the two grasp points (mm): the one two-arm goals and data use
(`sim.arms.GRASP_SEPARATION`), room for two instruments' jaws side by side."""
COVERAGE_WIDTH_MM = 20.0
"""Default std of the Gaussian reach w of a grasp: the neighbourhood one grasp point is taken to
move with it (about the width of a grasped fold on the 10-30 cm objects here)."""
NEED_SMOOTHING_MM = 10.0
"""Default std of the Gaussian that smooths the training-free need over neighbouring points."""
FLOOR_SPACINGS = 2.0
"""The training-free need ignores gaps up to this many goal-cloud point spacings: an unmoved
point of a randomly sampled surface is that far from the goal cloud's nearest point in about
1 case in 16 (and 1 in 500 for three spacings)."""
MAX_CANDIDATES = 512
"""More candidates than this are thinned by farthest-point sampling before the exact pair
search (512 candidates x 1024 support points: well under a second on one core)."""
NUM_SUPPORT = 1024
"""Support points the training-free need is estimated on (the predictor's own 1024 points)."""


class NoPairLeft(NoPointLeft):
    """Every pair far enough apart has a point within `exclude_radius` of a point tried."""


@dataclass
class PairInputs:
    """What a pair selector may look at: the two clouds and the candidates, plus the pair's
    constraints (separation, and the points each arm already tried)."""

    initial_cloud: np.ndarray
    """(N, 3) object cloud before the grasp (world frame, metres)."""
    goal_cloud: np.ndarray
    candidates: np.ndarray
    """(C, 3) graspable points; both answers are among them."""
    min_separation: float = MIN_SEPARATION_MM / 1e3
    """Metres; the two points are at least this far apart."""
    exclude: np.ndarray | None = None
    """(T, 3) points already tried by either arm (a re-grasp after a miss): both new points
    keep `exclude_radius` from each, so the next pair is a new pair, not the old one swapped."""
    exclude_first: np.ndarray | None = None
    """(T, 3) points only the first arm must keep away from (e.g. where it alone failed to
    hold); the second arm may still grasp there."""
    exclude_second: np.ndarray | None = None
    exclude_radius: float = REGRASP_RADIUS_MM / 1e3
    """Metres; the one-arm re-grasp radius (`control.config.REGRASP_RADIUS_MM`) by default."""

    @property
    def excludes(self) -> bool:
        """Whether any tried point is given."""
        return any(t is not None for t in (self.exclude, self.exclude_first, self.exclude_second))

    def _far(self, points: np.ndarray, tried: np.ndarray | None) -> np.ndarray:
        mp = MPInputs(
            self.initial_cloud,
            self.goal_cloud,
            self.candidates,
            exclude=tried,
            exclude_radius=self.exclude_radius,
        )
        return mp.far_from_tried(points)

    def allowed(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mask for the first arm, mask for the second) over `points`: True where at least
        `exclude_radius` from every point in `exclude` and in that arm's own list
        (`MPInputs.far_from_tried`)."""
        both = self._far(points, self.exclude)
        return (
            both & self._far(points, self.exclude_first),
            both & self._far(points, self.exclude_second),
        )


@dataclass
class PairSelection:
    """Two chosen grasp points and how they were chosen (JSON-ready via `to_dict`).

    `points[0]` is the first arm's; without per-arm exclusions the first is the point that
    covers more on its own."""

    points: np.ndarray
    """(2, 3) the chosen candidates."""
    candidate_indices: tuple[int, int]
    score: float
    """The pair objective F(i, j) (units of the need: metres x points for `pair-coverage`, a
    probability for `pair-predictor`)."""
    separation: float
    """Metres between the two points."""
    method: str
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "grasp_points": [[float(x) for x in p] for p in self.points],
            "candidate_indices": [int(i) for i in self.candidate_indices],
            "pair_score": float(self.score),
            "separation_mm": float(self.separation * 1e3),
            **self.details,
        }


@dataclass
class PairChoice:
    """What `best_pair` found: candidate rows, the pair objective and each point's own."""

    indices: tuple[int, int]
    score: float
    single_scores: tuple[float, float]
    """F(i, i) and F(j, j): what each point covers alone."""
    total_need: float
    pairs_searched: int
    """Ordered (first, second) pairs that met the separation and the exclusions."""
    candidates_searched: int


def coverage_weights(points: np.ndarray, support: np.ndarray, width: float) -> np.ndarray:
    """(P, K) Gaussian reach exp(-|points_i - support_k|^2 / (2 width^2)), float64."""
    d2 = ((points[:, None, :] - support[None, :, :]) ** 2).sum(axis=-1)
    return np.exp(-d2 / (2.0 * width**2))


def single_scores(
    candidates: np.ndarray, support: np.ndarray, need: np.ndarray, width: float
) -> np.ndarray:
    """(C,) what each candidate covers alone, sum_k need_k w_ik: the one-arm version of the
    objective, whose top two are what two independent arg-maxes would pick."""
    return coverage_weights(candidates, support, width) @ need


def _thin(candidates: np.ndarray, pool: np.ndarray, max_candidates: int) -> np.ndarray:
    """Rows of `pool` (candidate rows) kept for the search: all, or an order-free FPS subset."""
    if len(pool) <= max_candidates:
        return pool
    pts = candidates[pool]
    keep = farthest_point_sample(pts, max_candidates, centroid_farthest_index(pts))
    return pool[np.unique(keep)]


def _pair_search_space(
    cand: np.ndarray,
    allowed_first: np.ndarray | None,
    allowed_second: np.ndarray | None,
    min_separation: float,
    max_candidates: int,
    method: str,
) -> tuple[np.ndarray, np.ndarray]:
    """(pool: candidate rows searched, FPS-thinned to `max_candidates`; valid [P, P]: ordered
    pairs (first, second) of pool rows `min_separation` apart and allowed for their arms).

    One-line errors for fewer than two candidates, no two `min_separation` apart, a bad mask
    (ValueError) and for exclusions that leave no pair (`NoPairLeft`)."""
    if not (np.isfinite(min_separation) and min_separation > 0):
        raise ValueError(
            f"{method}: min_separation must be positive metres, got {min_separation!r}"
        )
    if int(max_candidates) < 2:
        raise ValueError(f"{method}: max_candidates must be at least 2, got {max_candidates}")
    if len(cand) < 2:
        raise ValueError(f"{method}: needs at least 2 candidates (graspable points), got 1")
    ok_a = np.ones(len(cand), bool) if allowed_first is None else np.asarray(allowed_first, bool)
    ok_b = np.ones(len(cand), bool) if allowed_second is None else np.asarray(allowed_second, bool)
    if ok_a.shape != (len(cand),) or ok_b.shape != (len(cand),):
        raise ValueError(f"{method}: allowed masks must have one entry per candidate")

    pool = _thin(cand, np.flatnonzero(ok_a | ok_b), int(max_candidates))
    whole = len(pool) == len(cand)
    everyone = pool if whole else _thin(cand, np.arange(len(cand)), int(max_candidates))
    d_all = np.sqrt(((cand[everyone, None] - cand[None, everyone]) ** 2).sum(-1))
    if d_all.max() < min_separation:
        raise ValueError(
            f"{method}: no two graspable points are {min_separation * 1e3:g} mm apart (the "
            f"farthest two are {d_all.max() * 1e3:.1f} mm); lower min_separation"
        )
    pts = cand[pool]
    dist = np.sqrt(((pts[:, None] - pts[None, :]) ** 2).sum(-1))
    valid = (dist >= min_separation) & ok_a[pool][:, None] & ok_b[pool][None, :]
    if not valid.any():
        raise NoPairLeft(
            f"{method}: every pair {min_separation * 1e3:g} mm apart has a point within "
            "exclude_radius of a point already tried"
        )
    return pool, valid


def best_pair(
    candidates: np.ndarray,
    support: np.ndarray,
    need: np.ndarray,
    *,
    width: float = COVERAGE_WIDTH_MM / 1e3,
    min_separation: float = MIN_SEPARATION_MM / 1e3,
    allowed_first: np.ndarray | None = None,
    allowed_second: np.ndarray | None = None,
    max_candidates: int = MAX_CANDIDATES,
    method: str = "pair",
) -> PairChoice:
    """The pair (i, j) of candidate rows maximising F(i, j) = sum_k need_k max(w_ik, w_jk)
    with |c_i - c_j| >= min_separation, i allowed for the first arm and j for the second.

    Exact over every pair of the (FPS-thinned to `max_candidates`) candidates. Support points
    whose need is below 1e-9 of the largest are left out of the sum (their share bounds the
    error). Ties go to the lowest rows; with both orders allowed, the first point is the one
    that covers more alone. Raises ValueError (one line) for fewer than two candidates or no
    two candidates `min_separation` apart, `NoPairLeft` when the exclusions leave no pair.
    """
    cand = check_candidates(candidates)
    sup = check_cloud(support, "support points", min_points=1)
    need = np.asarray(need, dtype=np.float64).reshape(-1)
    if need.shape != (len(sup),) or not np.isfinite(need).all() or (need < 0).any():
        raise ValueError(
            f"{method}: need must be {len(sup)} finite non-negative numbers, one per support "
            f"point (got shape {need.shape})"
        )
    if not (np.isfinite(width) and width > 0):
        raise ValueError(f"{method}: width must be positive metres, got {width!r}")
    pool, valid = _pair_search_space(
        cand, allowed_first, allowed_second, min_separation, max_candidates, method
    )
    pts = cand[pool]
    top = need.max() if len(need) else 0.0
    keep = need > 1e-9 * top if top > 0 else np.zeros(len(need), bool)
    w = coverage_weights(pts, sup[keep], width).astype(np.float32)
    nk = need[keep].astype(np.float32)
    alone = (w @ nk).astype(np.float64)  # F(i, i)
    score = np.full(valid.shape, -np.inf)
    rows = np.flatnonzero(valid.any(axis=1))
    cols = np.flatnonzero(valid.any(axis=0))
    wc = w[cols]
    block = max(1, int(2**24 // max(1, len(cols) * w.shape[1])))  # ~64 MB of float32 per block
    for s in range(0, len(rows), block):
        r = rows[s : s + block]
        overlap = np.minimum(w[r][:, None, :], wc[None, :, :]) @ nk  # sum_k need_k min(w_i, w_j)
        f = alone[r][:, None] + alone[cols][None, :] - overlap.astype(np.float64)
        score[np.ix_(r, cols)] = np.where(valid[np.ix_(r, cols)], f, -np.inf)
    a, b = np.unravel_index(int(np.argmax(score)), score.shape)
    if valid[b, a] and alone[b] > alone[a]:
        a, b = b, a  # same score (F is symmetric): the first arm takes the stronger point
    return PairChoice(
        (int(pool[a]), int(pool[b])),
        float(score[a, b]),
        (float(alone[a]), float(alone[b])),
        float(need.sum()),
        int(valid.sum()),
        int(len(pool)),
    )


def best_joint_pair(
    candidates: np.ndarray,
    log_prob: np.ndarray,
    *,
    min_separation: float = MIN_SEPARATION_MM / 1e3,
    allowed_first: np.ndarray | None = None,
    allowed_second: np.ndarray | None = None,
    max_candidates: int = MAX_CANDIDATES,
    method: str = "pair",
) -> PairChoice:
    """The pair (i, j) of candidate rows maximising the joint log-probability
    S(i, j) = max(a_i + b_j, b_i + a_j) of a two-channel score (`log_prob` (C, 2): a, b per
    candidate; the channels name the pair's two points in no order), with the constraints of
    `best_pair` (separation, each arm's allowed mask, the same thinning and errors).

    `single_scores` are each chosen point's best channel; `total_need` is 1 (the scores are
    log-probabilities). Ties go to the lowest rows; with both orders allowed, the first arm
    takes the point with the higher best channel.
    """
    cand = check_candidates(candidates)
    lp = np.asarray(log_prob, dtype=np.float64)
    if lp.shape != (len(cand), 2) or not np.isfinite(lp).all():
        raise ValueError(
            f"{method}: log_prob must be ({len(cand)}, 2) finite numbers, two per candidate "
            f"(got shape {lp.shape})"
        )
    pool, valid = _pair_search_space(
        cand, allowed_first, allowed_second, min_separation, max_candidates, method
    )
    a, b = lp[pool, 0], lp[pool, 1]
    joint = np.maximum(a[:, None] + b[None, :], b[:, None] + a[None, :])
    score = np.where(valid, joint, -np.inf)
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    alone = lp[pool].max(axis=1)
    if valid[j, i] and alone[j] > alone[i]:
        i, j = j, i  # same score (S is symmetric): the first arm takes the stronger point
    return PairChoice(
        (int(pool[i]), int(pool[j])),
        float(score[i, j]),
        (float(alone[i]), float(alone[j])),
        1.0,
        int(valid.sum()),
        int(len(pool)),
    )


def goal_spacing(goal: np.ndarray) -> float:
    """The goal cloud's median nearest-neighbour distance (metres): the gap an unmoved point
    shows to the goal cloud from sampling alone."""
    from scipy.spatial import cKDTree

    d = cKDTree(goal).query(goal, k=2)[0][:, 1]
    return float(np.median(d))


def motion_need(
    support: np.ndarray,
    goal_cloud: np.ndarray,
    smoothing: float = NEED_SMOOTHING_MM / 1e3,
    floor: float | None = None,
) -> np.ndarray:
    """(K,) how much each support point of the initial cloud must move, from the clouds alone.

    Each point's distance to the nearest goal point, less `floor` (default: `FLOOR_SPACINGS`
    goal-cloud point spacings, `goal_spacing`: the gap sampling alone leaves) and clipped at
    zero, then averaged over its neighbours with Gaussian weights of std `smoothing` (cut at 3
    std), so that a lone noisy point counts little. It sees gaps, not material motion: a part
    that slides along the surface shows none.
    """
    from scipy.spatial import cKDTree

    sup = check_cloud(support, "support points", min_points=1)
    goal = check_cloud(goal_cloud, "goal cloud", min_points=2)
    if not (np.isfinite(smoothing) and smoothing > 0):
        raise ValueError(f"motion need: smoothing must be positive metres, got {smoothing!r}")
    gap = cKDTree(goal).query(sup)[0]
    cut = FLOOR_SPACINGS * goal_spacing(goal) if floor is None else float(floor)
    raw = np.maximum(0.0, gap - cut)
    pairs = cKDTree(sup).sparse_distance_matrix(
        cKDTree(sup), 3 * smoothing, output_type="coo_matrix"
    )
    w = np.exp(-(pairs.data**2) / (2 * smoothing**2))
    num = np.bincount(pairs.row, w * raw[pairs.col], minlength=len(sup))
    den = np.bincount(pairs.row, w, minlength=len(sup))
    # sparse_distance_matrix leaves out zero distances (each point and itself): add them.
    return (num + raw) / (den + 1.0)


class PairSelector(Protocol):
    """A two-point method: the initial and goal clouds in, two candidates out."""

    method: str

    def select(self, inputs: PairInputs) -> PairSelection: ...


class _CoveragePair:
    """The shared pair search; subclasses say where the need comes from (`need`)."""

    method = "pair"

    def __init__(self, width: float, max_candidates: int) -> None:
        self.width = float(width)
        self.max_candidates = int(max_candidates)

    def need(
        self, initial_cloud: np.ndarray, goal_cloud: np.ndarray, candidates: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """(support points (K, 3), need (K,), details)."""
        raise NotImplementedError

    def select(self, inputs: PairInputs) -> PairSelection:
        cand = check_candidates(inputs.candidates)
        if len(cand) < 2:
            raise ValueError(
                f"{self.method}: needs at least 2 candidates (graspable points), got 1"
            )
        sup, need, details = self.need(inputs.initial_cloud, inputs.goal_cloud, cand)
        ok_a, ok_b = inputs.allowed(cand)
        c = best_pair(
            cand,
            sup,
            need,
            width=self.width,
            min_separation=inputs.min_separation,
            allowed_first=ok_a,
            allowed_second=ok_b,
            max_candidates=self.max_candidates,
            method=self.method,
        )
        details = {
            **details,
            "coverage": c.score / c.total_need if c.total_need > 0 else 0.0,
            "coverage_width_mm": self.width * 1e3,
        }
        return _selection(cand, c, self.method, inputs, details)


def _selection(
    cand: np.ndarray, c: PairChoice, method: str, inputs: PairInputs, details: dict[str, Any]
) -> PairSelection:
    """The `PairSelection` of a search's choice `c` over `cand`, with the search's numbers."""
    i, j = c.indices
    pts = cand[[i, j]].copy()
    sep = float(np.linalg.norm(pts[0] - pts[1]))
    details = {
        **details,
        "single_scores": list(c.single_scores),
        "min_separation_mm": inputs.min_separation * 1e3,
        "candidates_searched": c.candidates_searched,
        "pairs_searched": c.pairs_searched,
    }
    if inputs.excludes:
        details["exclude_radius_mm"] = inputs.exclude_radius * 1e3
    return PairSelection(pts, (i, j), c.score, sep, method, details)


class PairCoverageSelector(_CoveragePair):
    """Training-free: cover the two regions with the most `motion_need` (module docstring)."""

    method = "pair-coverage"

    def __init__(
        self,
        width: float = COVERAGE_WIDTH_MM / 1e3,
        smoothing: float = NEED_SMOOTHING_MM / 1e3,
        num_support: int = NUM_SUPPORT,
        max_candidates: int = MAX_CANDIDATES,
    ) -> None:
        super().__init__(width, max_candidates)
        self.smoothing = float(smoothing)
        self.num_support = int(num_support)

    def need(
        self, initial_cloud: np.ndarray, goal_cloud: np.ndarray, candidates: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        init = check_object_cloud(initial_cloud, "initial cloud")
        goal = check_object_cloud(goal_cloud, "goal cloud")
        sup = init
        if len(init) > self.num_support:
            sup = resample_order_free(init, self.num_support, name="initial cloud")
        sup = sup.astype(np.float64)
        need = motion_need(sup, goal, self.smoothing)
        return sup, need, {"support_points": len(sup), "max_need_mm": float(need.max() * 1e3)}

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[PairCoverageSelector, str]:
        note = (
            "pair-coverage: two grasp points covering the most motion need (each initial "
            "point's smoothed distance to the goal cloud), no model"
        )
        return cls(), note


class PairPredictorSelector(_CoveragePair):
    """The dense predictor's per-point probabilities as the need, on the points some candidate
    belongs to (the one-arm `predictor` rule: the fixed side and other ungraspable points are
    masked), renormalised to sum to 1."""

    method = "pair-predictor"

    def __init__(
        self,
        predictor: PredictorSelector,
        width: float = COVERAGE_WIDTH_MM / 1e3,
        max_candidates: int = MAX_CANDIDATES,
    ) -> None:
        super().__init__(width, max_candidates)
        arms = int(getattr(predictor.model.cfg, "arms", 1))
        if arms != 1:
            raise ValueError(
                f"{self.method}: needs a one-arm dense predictor; this one scores {arms} points "
                "per cloud point (use --pair-method pair-joint)"
            )
        self.predictor = predictor

    def need(
        self, initial_cloud: np.ndarray, goal_cloud: np.ndarray, candidates: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        from scipy.spatial import cKDTree

        pts, logits = self.predictor.scores(initial_cloud, goal_cloud)
        owned = np.zeros(len(pts), dtype=bool)
        owned[cKDTree(pts).query(candidates)[1]] = True
        prob = np.where(owned, np.exp(logits - logits[owned].max()), 0.0)
        prob /= prob.sum()
        return pts, prob, {"scored_points": len(pts), "graspable_points": int(owned.sum())}

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[PairPredictorSelector, str]:
        """The given dense predictor, else the type's shipped one, else the generalist."""
        path = req.predictor_checkpoint or shipped_predictor_checkpoint(
            req.shape, req.stiffness_kpa
        )
        if path is None:  # the one-arm method's error: how to give a predictor
            PredictorSelector.from_request(req)
        note = (
            "pair-predictor: two grasp points covering the most dense-predictor probability "
            f"(model {path})"
        )
        return cls(load_predictor_selector(path)), note


class PairJointSelector:
    """The two-arm dense predictor (`MPPredictor` with `arms=2`, trained on two-arm grasps by
    `train-mp-predictor --model.arms 2`): each channel's log-softmax over the scored points
    that some candidate belongs to (the one-arm `predictor` rule), read at each candidate's
    nearest scored point (nearer candidates first on a tie), and the pair of highest joint
    log-probability `best_joint_pair`, at least `min_separation` apart."""

    method = "pair-joint"

    def __init__(self, predictor: PredictorSelector, max_candidates: int = MAX_CANDIDATES) -> None:
        arms = int(getattr(predictor.model.cfg, "arms", 1))
        if arms != 2:
            raise ValueError(
                f"{self.method}: needs a two-arm dense predictor (arms 2, `train-mp-predictor "
                f"--model.arms 2`); this one scores {arms} point per cloud point"
            )
        self.predictor = predictor
        self.max_candidates = int(max_candidates)

    def log_probs(
        self, initial_cloud: np.ndarray, goal_cloud: np.ndarray, candidates: np.ndarray
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """((C, 2) each candidate's log-probability under the two channels, details)."""
        from scipy.spatial import cKDTree

        pts, logits = self.predictor.scores(initial_cloud, goal_cloud)
        dist, owner = cKDTree(pts).query(candidates)
        owned = np.zeros(len(pts), dtype=bool)
        owned[owner] = True
        top = logits[owned].max(axis=0)
        log_z = top + np.log(np.exp(logits[owned] - top).sum(axis=0))
        lp = logits[owner] - log_z - 1e-3 * dist[:, None]  # the tie-break: far less than 1e-4
        return lp, {"scored_points": len(pts), "graspable_points": int(owned.sum())}

    def select(self, inputs: PairInputs) -> PairSelection:
        cand = check_candidates(inputs.candidates)
        if len(cand) < 2:
            raise ValueError(
                f"{self.method}: needs at least 2 candidates (graspable points), got 1"
            )
        lp, details = self.log_probs(inputs.initial_cloud, inputs.goal_cloud, cand)
        ok_a, ok_b = inputs.allowed(cand)
        c = best_joint_pair(
            cand,
            lp,
            min_separation=inputs.min_separation,
            allowed_first=ok_a,
            allowed_second=ok_b,
            max_candidates=self.max_candidates,
            method=self.method,
        )
        details["pair_probability"] = float(np.exp(c.score))
        return _selection(cand, c, self.method, inputs, details)

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[PairJointSelector, str]:
        """The given two-arm predictor (`--mp-predictor`), else the shipped two-arm one."""
        path = req.predictor_checkpoint or shipped_generalist("mp_predictor", TWO_ARM_GENERALIST)
        if path is None:
            raise FileNotFoundError(
                f"{cls.method}: no two-arm dense predictor ships in this install; give one "
                "with --mp-predictor (made by `deformernet train-mp-predictor --model.arms 2`)"
            )
        note = (
            "pair-joint: the two grasp points of highest joint probability under the two-arm "
            f"dense predictor (model {path})"
        )
        return cls(load_predictor_selector(path)), note


class PairAlternateSelector:
    """Two pair methods taking turns over the re-grasps: the first pair and every second
    re-grasp from `first` (`pair-coverage`), the re-grasps between from `second`
    (`pair-joint`), each away from every point tried (`PairInputs.exclude`, two points per
    pair tried). The two methods succeed on partly different goals, so a miss by one is
    retried with the other's choice rather than with its own next best."""

    method = "pair-alternate"

    def __init__(self, first: PairSelector, second: PairSelector) -> None:
        self.first, self.second = first, second

    def select(self, inputs: PairInputs) -> PairSelection:
        tried = 0 if inputs.exclude is None else len(np.asarray(inputs.exclude).reshape(-1, 3))
        turn = self.second if (tried // 2) % 2 else self.first
        got = turn.select(inputs)
        got.details["chosen_by"] = got.method
        got.method = self.method
        return got

    @classmethod
    def from_request(cls, req: SelectorRequest) -> tuple[PairAlternateSelector, str]:
        joint, joint_note = PairJointSelector.from_request(req)
        note = f"pair-alternate: pair-coverage first, then turns with {joint_note}"
        return cls(PairCoverageSelector(), joint), note


PAIR_SELECTORS: dict[str, type[Any]] = {
    "pair-coverage": PairCoverageSelector,
    "pair-predictor": PairPredictorSelector,
    "pair-joint": PairJointSelector,
    "pair-alternate": PairAlternateSelector,
}
"""Pair method name -> selector class; each builds itself with `from_request(request)`."""
PAIR_METHODS = tuple(PAIR_SELECTORS)


def check_pair_method(method: str) -> str:
    """`method` if it is a registered pair selector, else one ValueError line naming them."""
    if method not in PAIR_SELECTORS:
        raise ValueError(f"pair method: {method!r}; choose one of {PAIR_METHODS}")
    return method


def build_pair_selector(method: str, req: SelectorRequest) -> tuple[PairSelector, str]:
    """(pair selector, a one-line note for results files) from the registry."""
    return PAIR_SELECTORS[check_pair_method(method)].from_request(req)


__all__ = [
    "COVERAGE_WIDTH_MM",
    "FLOOR_SPACINGS",
    "MAX_CANDIDATES",
    "MIN_SEPARATION_MM",
    "NEED_SMOOTHING_MM",
    "NUM_SUPPORT",
    "PAIR_METHODS",
    "PAIR_SELECTORS",
    "NoPairLeft",
    "PairAlternateSelector",
    "PairChoice",
    "PairCoverageSelector",
    "PairInputs",
    "PairJointSelector",
    "PairPredictorSelector",
    "PairSelection",
    "PairSelector",
    "best_joint_pair",
    "best_pair",
    "build_pair_selector",
    "check_pair_method",
    "coverage_weights",
    "goal_spacing",
    "motion_need",
    "single_scores",
]
