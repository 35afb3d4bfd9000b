"""Two grasp points chosen as a pair: the coverage objective, the training-free need, the
separation, re-grasps after a miss, bad inputs, and the shipped predictor's scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from deformernet.control.config import REGRASP_RADIUS_MM
from deformernet.control.manipulation_point import (
    MPInputs,
    NoPointLeft,
    PredictorSelector,
    SelectorRequest,
)
from deformernet.control.pair_selection import (
    MIN_SEPARATION_MM,
    PAIR_SELECTORS,
    NoPairLeft,
    PairCoverageSelector,
    PairInputs,
    PairJointSelector,
    PairPredictorSelector,
    best_joint_pair,
    best_pair,
    build_pair_selector,
    coverage_weights,
    motion_need,
    single_scores,
)
from deformernet.geometry.sampling import resample_order_free
from deformernet.models.grasp import candidates_from_cloud
from tests.control._helpers import box

torch.set_num_threads(1)

BIG = np.array([-0.05, 0.0])  # lifted 40 mm
SMALL = np.array([0.05, 0.0])  # lifted 20 mm, 100 mm away
PATCH_STD = 0.015


def sheet(rng: np.random.Generator, lifts: tuple[float, float], n: int = 4000) -> np.ndarray:
    """A flat 20 x 12 cm sheet (z = 0) whose two patches, at BIG and SMALL, are lifted by
    Gaussian bumps of height `lifts` (metres) and std PATCH_STD."""
    xy = np.column_stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.06, 0.06, n)])
    z = np.zeros(n)
    for centre, h in zip((BIG, SMALL), lifts, strict=True):
        z += h * np.exp(-((xy - centre) ** 2).sum(axis=1) / (2 * PATCH_STD**2))
    return np.column_stack([xy, z])


def in_patch(point: np.ndarray, centre: np.ndarray) -> bool:
    return bool(np.linalg.norm(point[:2] - centre) < 0.02)


@pytest.fixture(scope="module")
def two_patches() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(initial flat sheet, goal with both patches lifted, 300 candidates on the sheet)."""
    rng = np.random.default_rng(0)
    initial = sheet(rng, (0.0, 0.0))
    goal = sheet(rng, (0.04, 0.02))
    return initial, goal, resample_order_free(initial, 300).astype(np.float64)


def test_the_pair_covers_both_regions_where_two_argmaxes_pile_onto_one(two_patches) -> None:
    initial, goal, cand = two_patches
    sel = PairCoverageSelector()
    got = sel.select(PairInputs(initial, goal, cand))
    assert in_patch(got.points[0], BIG) and in_patch(got.points[1], SMALL), got.to_dict()
    assert np.array_equal(got.points, cand[list(got.candidate_indices)])
    # Two independent arg-maxes of the same scores (what each point covers alone): both on the
    # patch that must move most.
    sup, need, _ = sel.need(initial, goal, cand)
    alone = single_scores(cand, sup, need, sel.width)
    top2 = np.argsort(-alone)[:2]
    assert all(in_patch(cand[i], BIG) for i in top2)
    assert got.candidate_indices[0] == top2[0]  # the pair keeps the best single point
    # ... and as a pair they cover less than the chosen one.
    w = coverage_weights(cand[top2], sup, sel.width)
    assert (need * w.max(axis=0)).sum() < 0.8 * got.score
    assert got.separation >= MIN_SEPARATION_MM / 1e3
    assert 0 < got.details["coverage"] <= 1
    json.dumps(got.to_dict())


def test_a_greedy_second_point_stays_on_a_wide_region_the_pair_does_not() -> None:
    """The most-moving region is a ridge wider than the separation: the best point, then the
    best point at least min_separation from it, are both on the ridge; the pair takes the
    small patch instead, and covers more."""
    rng = np.random.default_rng(0)

    def ridge(lifted: bool, n: int = 5000) -> np.ndarray:
        xy = np.column_stack([rng.uniform(-0.12, 0.12, n), rng.uniform(-0.06, 0.06, n)])
        r = ((xy[:, 0] + 0.04) / 0.035) ** 2 + (xy[:, 1] / 0.015) ** 2
        p = ((xy - SMALL - [0.04, 0.0]) ** 2).sum(axis=1) / PATCH_STD**2
        z = 0.03 * np.exp(-r / 2) + 0.02 * np.exp(-p / 2)
        return np.column_stack([xy, z * lifted])

    initial, goal = ridge(False), ridge(True)
    cand = resample_order_free(initial, 300).astype(np.float64)
    sel = PairCoverageSelector()
    got = sel.select(PairInputs(initial, goal, cand))
    assert in_patch(got.points[1], SMALL + [0.04, 0.0]), got.to_dict()
    sup, need, _ = sel.need(initial, goal, cand)
    alone = single_scores(cand, sup, need, sel.width)
    first = int(np.argmax(alone))
    far = np.linalg.norm(cand - cand[first], axis=1) >= MIN_SEPARATION_MM / 1e3
    second = int(np.flatnonzero(far)[np.argmax(alone[far])])
    assert abs(cand[second, 0] + 0.04) < 0.06  # on the ridge
    greedy = (need * coverage_weights(cand[[first, second]], sup, sel.width).max(axis=0)).sum()
    assert greedy < 0.95 * got.score


def test_the_need_is_where_the_goal_moved_away(two_patches) -> None:
    initial, goal, _ = two_patches
    need = motion_need(initial[:1500], goal)
    pts = initial[:1500]
    near_big = np.linalg.norm(pts[:, :2] - BIG, axis=1) < 0.01
    near_small = np.linalg.norm(pts[:, :2] - SMALL, axis=1) < 0.01
    flat = (
        np.minimum(
            np.linalg.norm(pts[:, :2] - BIG, axis=1), np.linalg.norm(pts[:, :2] - SMALL, axis=1)
        )
        > 0.06
    )
    assert need[near_big].mean() > need[near_small].mean() > 5 * need[flat].mean()
    assert need[flat].mean() < 0.5e-3  # the sampling gap is mostly below the floor


def test_the_search_is_exact_over_pairs_and_honours_the_separation() -> None:
    rng = np.random.default_rng(3)
    cand = rng.uniform(-0.08, 0.08, (40, 3)) * [1, 1, 0.1]
    sup = rng.uniform(-0.08, 0.08, (60, 3)) * [1, 1, 0.1]
    need = rng.exponential(1.0, 60)
    w = coverage_weights(cand, sup, 0.02)
    for sep in (0.02, 0.05, 0.1, 0.15):
        got = best_pair(cand, sup, need, min_separation=sep)
        best, arg = -np.inf, None
        for i in range(40):
            for j in range(40):
                if np.linalg.norm(cand[i] - cand[j]) >= sep:
                    f = (need * np.maximum(w[i], w[j])).sum()
                    if f > best + 1e-9:
                        best, arg = f, {i, j}
        assert set(got.indices) == arg and got.score == pytest.approx(best, rel=1e-5)
        assert np.linalg.norm(cand[got.indices[0]] - cand[got.indices[1]]) >= sep


def test_a_miss_gives_the_next_best_pair(two_patches) -> None:
    initial, goal, cand = two_patches
    sel = PairCoverageSelector()
    first = sel.select(PairInputs(initial, goal, cand))
    again = sel.select(PairInputs(initial, goal, cand, exclude=first.points))
    r = REGRASP_RADIUS_MM / 1e3
    d = np.linalg.norm(again.points[:, None] - first.points[None], axis=-1)
    assert d.min() >= r and again.score <= first.score
    assert in_patch(again.points[0], BIG) and in_patch(again.points[1], SMALL)
    # It is the best pair left: brute force over the pairs the exclusion leaves.
    sup, need, _ = sel.need(initial, goal, cand)
    w = coverage_weights(cand, sup, sel.width)
    dc = np.linalg.norm(cand[:, None] - cand[None], axis=-1)
    far = np.linalg.norm(cand[:, None] - first.points[None], axis=-1).min(axis=1) >= r
    f = np.array([np.maximum(wi, w) @ need for wi in w])  # F(i, j), row by row
    f[~((dc >= MIN_SEPARATION_MM / 1e3) & far[:, None] & far[None])] = -np.inf
    assert again.score == pytest.approx(f.max(), rel=1e-5)
    # One arm's own list: only the first arm moves; the second may keep its point.
    own = sel.select(PairInputs(initial, goal, cand, exclude_first=first.points[:1]))
    assert np.linalg.norm(own.points[0] - first.points[0]) >= r
    # Nothing left: one line, a NoPointLeft (what re-grasp loops catch).
    with pytest.raises(NoPairLeft, match="exclude_radius") as err:
        sel.select(PairInputs(initial, goal, cand, exclude=first.points, exclude_radius=0.1))
    assert isinstance(err.value, NoPointLeft) and "\n" not in str(err.value)


def test_one_moving_region_still_gives_a_valid_pair(two_patches) -> None:
    initial, _, cand = two_patches
    goal = sheet(np.random.default_rng(1), (0.04, 0.0))
    got = PairCoverageSelector().select(PairInputs(initial, goal, cand, min_separation=0.04))
    assert in_patch(got.points[0], BIG)
    assert got.separation >= 0.04 and got.candidate_indices[0] != got.candidate_indices[1]
    assert got.details["single_scores"][1] < got.details["single_scores"][0]
    still = PairCoverageSelector().select(PairInputs(initial, initial, cand))  # nothing moves
    assert still.separation >= MIN_SEPARATION_MM / 1e3 and still.details["max_need_mm"] == 0


def test_bad_inputs_fail_in_one_line(two_patches) -> None:
    initial, goal, cand = two_patches
    sel = PairCoverageSelector()
    cases = [
        (PairInputs(initial, goal, cand[:1]), "at least 2 candidates"),
        (PairInputs(initial, goal, cand, min_separation=0.5), "lower min_separation"),
        (PairInputs(initial, goal, cand, min_separation=-1.0), "min_separation must be"),
        (PairInputs(initial[:10], goal, cand), "initial cloud"),
    ]
    for inputs, message in cases:
        with pytest.raises(ValueError, match=message) as err:
            sel.select(inputs)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="need must be"):
        best_pair(cand, cand, np.ones(3))
    with pytest.raises(ValueError, match="choose one of"):
        build_pair_selector("pair-best", SelectorRequest("box", 5))


def test_the_choice_is_deterministic_and_order_free(two_patches) -> None:
    initial, goal, cand = two_patches
    sel = PairCoverageSelector()
    a = sel.select(PairInputs(initial, goal, cand)).to_dict()
    assert sel.select(PairInputs(initial, goal, cand)).to_dict() == a
    rng = np.random.default_rng(5)
    perm = rng.permutation(len(cand))
    b = sel.select(PairInputs(initial[rng.permutation(len(initial))], goal, cand[perm]))
    assert np.allclose(b.points, a["grasp_points"]) and b.score == pytest.approx(a["pair_score"])


def test_many_candidates_are_thinned_and_indexed_in_the_callers_list(two_patches) -> None:
    initial, goal, _ = two_patches
    got = PairCoverageSelector(max_candidates=200).select(PairInputs(initial, goal, initial))
    assert got.details["candidates_searched"] == 200
    assert np.array_equal(got.points, initial[list(got.candidate_indices)])
    assert in_patch(got.points[0], BIG) and in_patch(got.points[1], SMALL)


def test_the_registry_builds_both_with_the_shipped_predictor_on_a_box() -> None:
    assert set(PAIR_SELECTORS) == {
        "pair-coverage",
        "pair-predictor",
        "pair-joint",
        "pair-alternate",
    }
    req = SelectorRequest("box", 5)
    sel, note = build_pair_selector("pair-predictor", req)
    assert isinstance(sel, PairPredictorSelector) and "generalist" in note
    rng = np.random.default_rng(0)
    initial, goal = box(rng)[::4], box(rng, lift=0.04)[::4]
    cand = candidates_from_cloud(initial, "ymin:25%")
    got = sel.select(PairInputs(initial, goal, cand))
    assert got.separation >= MIN_SEPARATION_MM / 1e3
    assert np.array_equal(got.points, cand[list(got.candidate_indices)])
    assert 0 < got.score <= 1 + 1e-6 and got.details["graspable_points"] > 0
    json.dumps(got.to_dict())
    coverage, note = build_pair_selector("pair-coverage", req)
    assert isinstance(coverage, PairCoverageSelector) and "no model" in note
    joint, note = build_pair_selector("pair-joint", req)  # the shipped two-arm predictor
    assert isinstance(joint, PairJointSelector) and "generalist_two_arm" in note
    got = joint.select(PairInputs(initial, goal, cand))
    assert got.separation >= MIN_SEPARATION_MM / 1e3
    assert np.array_equal(got.points, cand[list(got.candidate_indices)])


def _grid_candidates() -> np.ndarray:
    """A 21 x 13 grid of candidates, 10 mm apart, over the sheet (z = 0)."""
    x, y = np.meshgrid(np.linspace(-0.1, 0.1, 21), np.linspace(-0.06, 0.06, 13))
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def _peaks(cand: np.ndarray, a: np.ndarray, b: np.ndarray, std: float = 0.01) -> np.ndarray:
    """(C, 2) log-probabilities: channel 0 a Gaussian bump at `a`, channel 1 at `b` (xy)."""
    logits = np.column_stack([-((cand[:, :2] - c) ** 2).sum(axis=1) / (2 * std**2) for c in (a, b)])
    return logits - np.log(np.exp(logits).sum(axis=0))


def test_the_joint_pair_takes_each_channels_peak_in_either_order() -> None:
    cand = _grid_candidates()
    lp = _peaks(cand, BIG, SMALL)
    got = best_joint_pair(cand, lp)
    assert {tuple(np.round(p[:2], 3)) for p in cand[list(got.indices)]} == {
        tuple(BIG),
        tuple(SMALL),
    }
    swapped = best_joint_pair(cand, lp[:, ::-1])
    assert set(swapped.indices) == set(got.indices)
    assert got.score == pytest.approx(lp[got.indices[0]].max() + lp[got.indices[1]].max())


def test_the_joint_pair_keeps_the_separation_when_both_channels_peak_close() -> None:
    cand = _grid_candidates()
    near = BIG + np.array([0.03, 0.0])  # 30 mm from BIG, under the 50 mm separation
    got = best_joint_pair(cand, _peaks(cand, BIG, near), min_separation=0.05)
    a, b = cand[list(got.indices)]
    assert np.linalg.norm(a - b) >= 0.05 - 1e-9
    # A brute-force search over every allowed pair finds the same best score.
    lp = _peaks(cand, BIG, near)
    d = np.linalg.norm(cand[:, None] - cand[None], axis=-1)
    brute = np.maximum(lp[:, None, 0] + lp[None, :, 1], lp[:, None, 1] + lp[None, :, 0])
    assert got.score == pytest.approx(np.where(d >= 0.05, brute, -np.inf).max())


def test_the_joint_pair_honours_each_arms_exclusions_and_bad_input() -> None:
    cand = _grid_candidates()
    lp = _peaks(cand, BIG, SMALL)
    at_big = np.linalg.norm(cand[:, :2] - BIG, axis=1) < 1e-6
    got = best_joint_pair(cand, lp, allowed_first=~at_big)
    assert not at_big[got.indices[0]] and at_big[got.indices[1]]  # the second arm takes BIG
    with pytest.raises(NoPairLeft):
        best_joint_pair(cand, lp, allowed_first=np.zeros(len(cand), bool))
    with pytest.raises(ValueError, match=r"log_prob must be \(273, 2\)"):
        best_joint_pair(cand, lp[:, :1])
    with pytest.raises(ValueError, match="log_prob"):
        best_joint_pair(cand, np.where(at_big[:, None], np.nan, lp))


def _tiny_predictor(arms: int) -> PredictorSelector:
    from deformernet.models.config import MPPredictorConfig
    from deformernet.models.mp_predictor import MPPredictor
    from tests.control._helpers import TINY_ENCODER

    torch.manual_seed(0)
    cfg = MPPredictorConfig(encoder=TINY_ENCODER, fp=((16,), (16,), (16,)), head=(16,), arms=arms)
    return PredictorSelector(MPPredictor(cfg))


def test_pair_joint_chooses_a_valid_pair_from_a_two_arm_predictor() -> None:
    rng = np.random.default_rng(0)
    initial, goal = box(rng)[::4], box(rng, lift=0.04)[::4]
    cand = candidates_from_cloud(initial, "ymin:25%")
    sel = PairJointSelector(_tiny_predictor(2))
    got = sel.select(PairInputs(initial, goal, cand))
    assert got.method == "pair-joint" and got.separation >= MIN_SEPARATION_MM / 1e3
    assert np.array_equal(got.points, cand[list(got.candidate_indices)])
    assert 0 < got.details["pair_probability"] <= 1
    lp, _ = sel.log_probs(initial, goal, cand)
    assert lp.shape == (len(cand), 2) and (lp <= 1e-12).all()
    json.dumps(got.to_dict())
    tried = got.points
    again = sel.select(PairInputs(initial, goal, cand, exclude=tried))
    far = np.linalg.norm(again.points[:, None] - tried[None], axis=-1).min()
    assert far >= REGRASP_RADIUS_MM / 1e3 - 1e-9


def test_each_pair_method_refuses_the_other_kind_of_predictor() -> None:
    with pytest.raises(ValueError, match="pair-joint: needs a two-arm dense predictor"):
        PairJointSelector(_tiny_predictor(1))
    with pytest.raises(ValueError, match="pair-predictor: needs a one-arm dense predictor"):
        PairPredictorSelector(_tiny_predictor(2))
    rng = np.random.default_rng(0)
    initial, goal = box(rng)[::4], box(rng, lift=0.04)[::4]
    cand = candidates_from_cloud(initial, "ymin:25%")
    with pytest.raises(ValueError, match="scores a two-arm pair"):
        _tiny_predictor(2).select(MPInputs(initial, goal, cand))


def test_pair_joint_without_a_two_arm_predictor_names_the_option(monkeypatch) -> None:
    import deformernet.control.pair_selection as ps

    monkeypatch.setattr(ps, "shipped_generalist", lambda kind, name: None)
    with pytest.raises(FileNotFoundError, match="--mp-predictor"):
        build_pair_selector("pair-joint", SelectorRequest("box", 5))


def test_pair_alternate_takes_turns_over_the_re_grasps(two_patches) -> None:
    from deformernet.control.pair_selection import PairAlternateSelector

    initial, goal, cand = two_patches

    class Named(PairCoverageSelector):
        def __init__(self, name: str, width: float) -> None:
            super().__init__(width=width)
            self.method = name

    sel = PairAlternateSelector(Named("a", 0.02), Named("b", 0.05))
    tried: list[np.ndarray] = []
    chosen = []
    for _ in range(4):
        exclude = np.concatenate(tried) if tried else None
        got = sel.select(PairInputs(initial, goal, cand, exclude=exclude))
        assert got.method == "pair-alternate"
        chosen.append(got.details["chosen_by"])
        if tried:  # each new pair keeps away from every point tried
            far = np.linalg.norm(got.points[:, None] - np.concatenate(tried)[None], axis=-1)
            assert far.min() >= REGRASP_RADIUS_MM / 1e3 - 1e-9
        tried.append(got.points)
    assert chosen == ["a", "b", "a", "b"]
    built, note = build_pair_selector("pair-alternate", SelectorRequest("box", 5))
    assert isinstance(built.first, PairCoverageSelector)
    assert isinstance(built.second, PairJointSelector) and "pair-coverage first" in note
