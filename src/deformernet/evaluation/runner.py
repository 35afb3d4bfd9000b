"""What every `deformernet evaluate ...` experiment shares: the output folder, a resumable
store of finished episodes, the progress bar, and results.json.

An experiment plans its episodes as string keys before any work, asks `run.done(key)` before
each, hands each finished row to `run.add(key, row)` (written at once, atomically, one JSON
file per episode under `OUT/episodes/`), and ends with `run.results(fields)` and
`write_results_json`. Because rows are on disk as soon as they exist, rerunning the same
command into the same `--out` after an interruption (Ctrl-C, a lost machine) runs only the
episodes that are missing and gives the same results as one uninterrupted run; a folder that
holds another evaluation's episodes is refused. Used as a context manager, the run closes
the bar and whatever it was given to close (the simulator, a viewer), error or not.

The experiments differ in what an episode is (a goal and a grasp, a noise level, a method, a
plane, a vessel placement) and in their summaries and figures; this module holds none of
that.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar

from tqdm import tqdm

from deformernet.config import (
    atomic_write_text,
    check_output_dir,
    command_line,
    save_resolved_config,
    to_dict,
)

RESUME_IGNORED = ("progress", "out", "view", "view_out")
"""Options that may change between an interrupted run and its resumption (they change where
and how results are shown, not the results)."""

MARK = "evaluation.json"
"""The file in `OUT/episodes/` that records the options the finished episodes were run with."""


class _Closable(Protocol):
    def close(self) -> Any: ...


C = TypeVar("C", bound=_Closable)


class EpisodeStore:
    """Finished rows of one evaluation, one JSON file each, written atomically."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def has(self, key: str) -> bool:
        return self._path(key).is_file()

    def put(self, key: str, row: Mapping[str, Any]) -> None:
        atomic_write_text(self._path(key), json.dumps(to_dict(dict(row))) + "\n")

    def get(self, key: str) -> dict[str, Any]:
        return json.loads(self._path(key).read_text())


def check_resumable(
    cfg: Any,
    out: Path,
    ignored: Sequence[str] = (),
    defaults_left_out: Mapping[str, Any] | None = None,
) -> None:
    """Refuse an `out` whose finished episodes came from another evaluation (an option other
    than `RESUME_IGNORED` and `ignored` differs); record this run's options for the next
    resumption. Options at the value given in `defaults_left_out` are left out of the record,
    so records written before such an option existed still match."""
    skip = set(RESUME_IGNORED) | set(ignored)
    mine = {k: v for k, v in to_dict(cfg).items() if k not in skip}
    for k, default in (defaults_left_out or {}).items():
        if mine.get(k) == default:
            mine.pop(k, None)
    mark = Path(out) / "episodes" / MARK
    finished = mark.is_file() and any(p != mark for p in mark.parent.glob("*.json"))
    if finished:
        theirs = json.loads(mark.read_text())
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        if diff:
            raise ValueError(
                f"--out {out}: holds finished episodes of another evaluation (it differs in "
                f"{', '.join(diff)}); choose another --out or delete {mark.parent}"
            )
        return
    mark.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(mark, json.dumps(mine, indent=1) + "\n")


class EvaluationRun:
    """One evaluation's output folder, episode store, progress bar and results file.

    `command` is the CLI name (`"evaluate mp"`), recorded with the command line in results;
    `plan` lists every episode's key in the order the rows are reported. Construction checks
    `out` and the resume record, then creates the folder and saves the resolved config, so
    call it once the options are validated and the models loaded.
    """

    def __init__(
        self,
        command: str,
        cfg: Any,
        out: Path,
        plan: Sequence[str],
        *,
        progress: bool = True,
        desc: str = "episodes",
        unit: str = "ep",
        ignored: Sequence[str] = (),
        defaults_left_out: Mapping[str, Any] | None = None,
    ) -> None:
        keys = [str(k) for k in plan]
        if len(set(keys)) != len(keys):
            raise ValueError(f"{command}: the episode plan repeats keys")
        self.command, self.out, self.plan = command, Path(out), keys
        check_output_dir(self.out)
        check_resumable(cfg, self.out, ignored, defaults_left_out)
        self.out.mkdir(parents=True, exist_ok=True)
        save_resolved_config(self.out, cfg)
        self.store = EpisodeStore(self.out / "episodes")
        self.progress = progress
        self.bar = tqdm(
            total=len(keys),
            initial=sum(self.store.has(k) for k in keys),
            desc=desc,
            unit=unit,
            disable=not progress,
        )
        self._closing: list[_Closable] = []
        self.t0 = time.perf_counter()

    def __enter__(self) -> EvaluationRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def closing(self, resource: C) -> C:
        """Close `resource` (a world, a viewer) when the run ends; returns it."""
        self._closing.append(resource)
        return resource

    def close(self) -> None:
        """Close the bar and every resource given to `closing`, the last given first."""
        self.bar.close()
        while self._closing:
            self._closing.pop().close()

    def done(self, key: str) -> bool:
        """Whether the episode `key` finished in this or an earlier run into the same --out."""
        return self.store.has(str(key))

    def add(self, key: str, row: Mapping[str, Any], **postfix: Any) -> Mapping[str, Any]:
        """Store a finished episode's row and advance the bar (`postfix`: shown beside it)."""
        self.store.put(str(key), row)
        self.bar.update(1)
        if postfix:
            self.bar.set_postfix(**postfix)
        return row

    def note(self, line: str) -> None:
        """Print a line about the episode just run, above the bar (nothing with
        --no-progress)."""
        if self.progress:
            tqdm.write(line)

    @property
    def rows(self) -> list[dict[str, Any]]:
        """The finished episodes' rows in plan order (as stored: JSON types)."""
        return [self.store.get(k) for k in self.plan if self.store.has(k)]

    @property
    def seconds(self) -> float:
        """Wall-clock seconds since this run started (a resumed run counts its own)."""
        return time.perf_counter() - self.t0

    def results(self, fields: Mapping[str, Any]) -> dict[str, Any]:
        """results.json's content: the command line, the experiment's `fields`, then every
        row (`episodes`) and the wall-clock seconds."""
        return {
            "command": command_line(self.command, None),
            **fields,
            "episodes": self.rows,
            "wall_seconds": self.seconds,
        }


def write_results_json(out: Path, results: Mapping[str, Any]) -> None:
    """Write `out`/results.json atomically (tuples as lists, numpy scalars as numbers)."""
    text = json.dumps(to_dict(dict(results)), indent=2) + "\n"
    atomic_write_text(Path(out) / "results.json", text)


def load_servo_policy(checkpoint: Path | str | None, shape: str, stiffness: int) -> tuple[Any, str]:
    """The servo policy of `checkpoint` (a run folder or `shipped:NAME`; None: the shipped
    model for the object type), with the path it came from for the results."""
    # imported here, not at the top: the evaluation configs are read for `--help`, which must
    # not load torch
    from deformernet.models.policy import load_policy
    from deformernet.models.zoo import resolve_checkpoint

    path = resolve_checkpoint(checkpoint, shape, stiffness)
    return load_policy(path), str(path)


__all__ = [
    "MARK",
    "RESUME_IGNORED",
    "EpisodeStore",
    "EvaluationRun",
    "check_resumable",
    "load_servo_policy",
    "write_results_json",
]
