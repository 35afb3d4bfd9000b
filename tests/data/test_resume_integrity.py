"""Resuming `generate` verifies every existing chunk (sha256 from meta.json, else Fletcher-32)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import pytest

from deformernet.commands.generate import main as main_generate
from deformernet.data.config import GenerateConfig
from deformernet.data.format import CorruptChunkError, chunk_path, file_sha256
from deformernet.data.generate import run_generate
from tests.data._helpers import tiny_generate_config


def _cfg(out: Path) -> GenerateConfig:
    return tiny_generate_config(out, organized_size=0)


@pytest.fixture(scope="module")
def done(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("resume") / "box5"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(out.parent)
        return run_generate(_cfg(out))


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _flip_64_bytes(path: Path) -> None:
    """Overwrite 64 bytes in the middle of the first cloud row (the file keeps its size)."""
    with h5py.File(path, "r") as f:
        info = f["checkpoints/cloud"].id.get_chunk_info(0)
    raw = bytearray(path.read_bytes())
    at = info.byte_offset + info.size // 2 - 32
    raw[at : at + 64] = bytes(b ^ 0x5A for b in raw[at : at + 64])
    path.write_bytes(bytes(raw))


def test_resume_refuses_a_chunk_whose_sha256_differs(done: Path, tmp_path: Path) -> None:
    root = tmp_path / "copy"
    shutil.copytree(done, root)
    p = chunk_path(root, 1)
    size = p.stat().st_size
    _flip_64_bytes(p)
    assert p.stat().st_size == size
    meta_before = (root / "meta.json").read_text()
    with pytest.raises(SystemExit, match=r"pair_00001\.h5.*sha256 .* meta.json recorded"):
        main_generate(_args(root))
    assert (root / "meta.json").read_text() == meta_before, "meta.json must not adopt the damage"
    assert file_sha256(p) not in meta_before
    # As the message says: delete the chunk, run the same command, and it is regenerated.
    p.unlink()
    main_generate(_args(root))
    meta = json.loads((root / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["runs"][-1]["generated_pairs"] == 1
    with h5py.File(p, "r") as a, h5py.File(chunk_path(done, 1), "r") as b:  # same seeds
        assert (a["checkpoints/cloud"][()] == b["checkpoints/cloud"][()]).all()


def test_resume_checks_fletcher32_of_chunks_meta_does_not_list(done: Path, tmp_path: Path) -> None:
    # A run killed before it finished has chunks that meta.json does not list yet.
    root = tmp_path / "killed"
    shutil.copytree(done, root)
    meta = json.loads((root / "meta.json").read_text())
    meta["chunks"] = []
    (root / "meta.json").write_text(json.dumps(meta))
    _flip_64_bytes(chunk_path(root, 0))
    with pytest.raises(CorruptChunkError, match=r"pair_00000\.h5"):
        run_generate(_cfg(root))


def test_resume_of_an_intact_dataset_keeps_every_chunk(done: Path, tmp_path: Path) -> None:
    root = tmp_path / "intact"
    shutil.copytree(done, root)
    before = {p.name: file_sha256(p) for p in (root / "chunks").iterdir()}
    run_generate(_cfg(root))
    meta = json.loads((root / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["runs"][-1]["generated_pairs"] == 0
    assert {Path(c["file"]).name: c["sha256"] for c in meta["chunks"]} == before


def _args(root: Path) -> list[str]:
    return [
        "--out", str(root), "--pairs", "2", "--targets", "2", "--target-vertices", "150",
        "--displacement-scale", "0.3", "--organized-size", "0", "--no-progress",
        "--world.hold-time", "0.2", "--world.settle-time", "0.5",
    ]  # fmt: skip
