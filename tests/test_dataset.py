"""The `.tsd` dataset file: reading API, samples and mirroring, and refusal of bad files.

Every dataset here is collected for real (pymunk rig, real files) with small quotas.
"""

from __future__ import annotations

import pickle
import shutil
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from toolstudio import paper
from toolstudio.config import RigConfig
from toolstudio.data.collect import CollectConfig
from toolstudio.data.dataset import (
    Dataset,
    DatasetError,
    SampleBatch,
    hash_content,
    open_quietly,
)
from toolstudio.data.fileformat import (
    KIND_MOVE,
    KIND_TOOL,
    KIND_TOOL_END,
    MAGIC,
    PREAMBLE_SIZE,
    TruncatedTailWarning,
    scan,
)
from toolstudio.data.session import collect_dataset
from toolstudio.imaging import chamfer, mirror

SMALL = CollectConfig(C_changed=3, C_unchanged=2, C_seq=4, max_attempts=80)
TOOLS = 3


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ds") / "small.tsd"
    collect_dataset(path, tools=TOOLS, seed=3, cfg=SMALL, workers=1, progress=False)
    return path


def test_sizes_follow_the_paper_formula(small: Path) -> None:
    ds = Dataset.open(small)
    per_move = 2 * (1 + SMALL.C_seq)
    assert ds.n_tools == TOOLS
    assert ds.n_moves == TOOLS * (SMALL.C_changed + SMALL.C_unchanged)
    assert len(ds) == ds.n_moves * per_move
    assert ds.samples_per_move == per_move
    assert ds.rig == RigConfig()
    assert ds.header["seed"] == 3 and ds.header["collect"]["C_seq"] == SMALL.C_seq
    assert ds.tool_images().shape == (TOOLS, 64, 64)
    assert len(ds.tool_wires()) == TOOLS
    assert ds.incomplete_tools == []
    # the paper-sized figure: 48 tools × 15 moves × 2(1 + 24)
    assert 48 * (paper.C_changed + paper.C_unchanged) * 2 * (1 + paper.C_seq) == 36_000


def test_samples_are_the_stored_frames_and_mirroring_flips_images_and_u(small: Path) -> None:
    ds = Dataset.open(small)
    p = ds.pairs_per_move
    for m in (0, ds.n_moves - 1):
        move = ds.move(m)
        idx = np.arange(m * ds.samples_per_move, (m + 1) * ds.samples_per_move)
        b = ds.get(idx)
        assert isinstance(b, SampleBatch) and len(b) == 2 * p
        assert b.s_initial.dtype == np.uint8 and b.s_initial.shape == (2 * p, 64, 64)
        assert b.u.dtype == np.float32 and b.u.shape == (2 * p, 4)
        assert set(np.unique(b.s_initial)) <= {0, 1}
        assert not b.mirrored[:p].any() and b.mirrored[p:].all()
        assert tuple(move.pairs[0]) == (0, len(move.frames) - 1)  # pair 0 = (s_start, s_end)
        assert np.all(move.pairs[:, 0] < move.pairs[:, 1])
        t = ds.tool_images()[b.tool_id[0]]
        for k, (f_from, f_to) in enumerate(move.pairs):
            assert np.array_equal(b.s_initial[k], move.frames[f_from])
            assert np.array_equal(b.s_final[k], move.frames[f_to])
            expect_u = np.concatenate([move.thetas[f_from], move.thetas[f_to]]).astype(np.float32)
            assert np.array_equal(b.u[k], expect_u)
            assert np.array_equal(b.t[k], t)
            # the mirrored twin: Mirror(s), Mirror(t), −u
            assert np.array_equal(b.s_initial[p + k], mirror(move.frames[f_from]))
            assert np.array_equal(b.s_final[p + k], mirror(move.frames[f_to]))
            assert np.array_equal(b.t[p + k], mirror(t))
            assert np.array_equal(b.u[p + k], -expect_u)
        assert not np.array_equal(b.t[0], b.t[p])  # a random tool is not symmetric


def test_changed_flags_are_the_chamfer_rule_per_sample(small: Path) -> None:
    ds = Dataset.open(small)
    b = ds.get(np.arange(len(ds)))
    d = np.array([chamfer(a, c) for a, c in zip(b.s_initial, b.s_final, strict=True)])
    assert np.array_equal(b.changed, d >= paper.d_thre)
    assert np.array_equal(ds.sample_changed(), b.changed)
    assert np.array_equal(ds.sample_tool_ids(), b.tool_id)
    assert np.array_equal(ds.sample_mirrored(), b.mirrored)
    # pair 0 of every move is its (s_start, s_end): C_changed changed moves per tool
    starts = ds.sample_changed()[:: ds.samples_per_move].reshape(TOOLS, -1)
    assert np.all(starts.sum(axis=1) == SMALL.C_changed)


def test_get_takes_any_order_and_refuses_bad_indices(small: Path) -> None:
    ds = Dataset.open(small)
    idx = np.array([len(ds) - 1, 0, 7, 7])
    b = ds.get(idx)
    one = ds.get([7])
    assert np.array_equal(b.s_final[2], one.s_final[0]) and np.array_equal(b.u[3], one.u[0])
    assert len(ds.get(np.array([], dtype=np.int64))) == 0
    with pytest.raises(IndexError, match="out of range"):
        ds.get([len(ds)])
    with pytest.raises(IndexError):
        ds.get([-1])
    assert len(ds.get([])) == 0  # an empty list is float64 to numpy: no index, no error
    for bad in (np.zeros((2, 2), dtype=np.int64), [0.5], [1.0]):
        with pytest.raises(IndexError, match="1-D array of sample indices"):
            ds.get(bad)


def test_pickles_without_the_file_contents(small: Path) -> None:
    ds = Dataset.open(small)
    ds.get([0])  # maps the file
    blob = pickle.dumps(ds)
    assert len(blob) < small.stat().st_size / 2
    again = pickle.loads(blob)
    assert np.array_equal(again.get([5]).s_initial, ds.get([5]).s_initial)


def test_truncated_tail_is_dropped_with_a_warning(small: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.tsd"
    shutil.copy(small, cut)
    full = Dataset.open(small)
    with cut.open("r+b") as f:  # the last record is the last tool's end; cut into the move before
        f.truncate(full._move_refs[-1].offset + 100)
    with pytest.warns(TruncatedTailWarning, match="incomplete record"):
        ds = Dataset.open(cut)
    assert ds.n_moves == full.n_moves - 1
    assert ds.incomplete_tools == [TOOLS - 1]
    assert np.array_equal(ds.get([0]).s_final, full.get([0]).s_final)


def test_zero_filled_tail_counts_as_truncated(small: Path, tmp_path: Path) -> None:
    bad = tmp_path / "zeros.tsd"
    shutil.copy(small, bad)
    with bad.open("ab") as f:
        f.write(bytes(4096))
    with pytest.warns(TruncatedTailWarning, match="zero bytes"):
        assert Dataset.open(bad).n_moves == Dataset.open(small).n_moves


def _copy_with(small: Path, tmp_path: Path, at: int, data: bytes) -> Path:
    bad = tmp_path / "bad.tsd"
    raw = bytearray(small.read_bytes())
    raw[at : at + len(data)] = data
    bad.write_bytes(bytes(raw))
    return bad


def test_corrupt_middle_record_is_refused(small: Path, tmp_path: Path) -> None:
    ref = Dataset.open(small)._move_refs[2]
    at = ref.offset + ref.length // 2
    byte = small.read_bytes()[at]
    bad = _copy_with(small, tmp_path, at, bytes([byte ^ 0x10]))
    with pytest.raises(DatasetError, match="checksum mismatch"):
        Dataset.open(bad)


def test_corrupt_length_field_is_refused_not_taken_for_a_tail(small: Path, tmp_path: Path) -> None:
    ref = Dataset.open(small)._move_refs[1]
    at = ref.offset - 1 - 8  # the record's length prefix
    bad = _copy_with(small, tmp_path, at, struct.pack("<I", 10**6))
    with pytest.raises(DatasetError, match="corrupt record header"):
        Dataset.open(bad)


def test_foreign_empty_and_wrong_version_files_are_refused(small: Path, tmp_path: Path) -> None:
    foreign = tmp_path / "notes.tsd"
    foreign.write_text("hello, this is not a dataset\n" * 10)
    with pytest.raises(DatasetError, match="not a toolstudio dataset"):
        Dataset.open(foreign)
    empty = tmp_path / "empty.tsd"
    empty.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty"):
        Dataset.open(empty)
    newer = _copy_with(small, tmp_path, len(MAGIC), struct.pack("<I", 99))
    with pytest.raises(DatasetError, match="format version 99"):
        Dataset.open(newer)
    head_only = tmp_path / "head.tsd"
    head_only.write_bytes(small.read_bytes()[: PREAMBLE_SIZE + 20])
    with pytest.raises(DatasetError, match="no complete header"):
        Dataset.open(head_only)
    with pytest.raises(DatasetError, match="cannot open"):
        Dataset.open(tmp_path / "missing.tsd")


def test_scan_reads_every_record_once(small: Path) -> None:
    kinds: list[bytes] = []
    result = scan(small, lambda ref, payload: kinds.append(ref.kind))
    assert result.tail_problem is None and result.good_end == small.stat().st_size
    n_moves = TOOLS * (SMALL.C_changed + SMALL.C_unchanged)
    assert kinds.count(b"T") == TOOLS and kinds.count(b"E") == TOOLS
    assert kinds.count(b"M") == n_moves


def test_open_quietly_opens_clean_and_truncated_files_without_warnings(
    small: Path, tmp_path: Path
) -> None:
    cut = tmp_path / "cut.tsd"
    shutil.copy(small, cut)
    full = Dataset.open(small)
    with cut.open("r+b") as f:
        f.truncate(full._move_refs[-1].offset + 100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert open_quietly(small).n_moves == full.n_moves
        assert open_quietly(cut).n_moves == full.n_moves - 1  # the tail is still dropped


# The content hash of the `small` fixture (seed 3, 3 tools, SMALL). A change here means a
# collection no longer reproduces the datasets collected before it (the hashes in models' and
# exports' metadata): change it only on purpose, and say so. Changed on 2026-12-24, on purpose:
# the distance transform became exact and the same on every CPU (`imaging.distance_to_white`);
# the hash before it (c42696df…) held on AVX2 machines only, through Intel IPP's AVX2 code path.
SMALL_CONTENT_HASH = "daba044b6334c188564934a81e3d696326b114dd6c5359a517a20e60d13f8adf"


def _records(*tools: list[tuple[bytes, bytes]]):
    return iter([(i, [(k, memoryview(p)) for k, p in recs]) for i, recs in enumerate(tools)])


def test_the_content_hash_frames_each_record_by_kind_and_length() -> None:
    """Without the framing, records that move bytes between them would hash alike."""
    head = {"format_version": 1, "seed": 7, "rig": {"a": 1}, "created": "not content"}
    tool = [(KIND_TOOL, b"tool"), (KIND_MOVE, b"move-0"), (KIND_TOOL_END, b"")]
    golden = "5d2521cd69a01e40d7a28bdb931a13482b4f8778b1153791de8637c2a051b779"
    assert hash_content(head, _records(tool, [(KIND_TOOL, b"t1")])) == golden
    assert hash_content(head | {"created": "later"}, _records(tool, [(KIND_TOOL, b"t1")])) == golden
    split = hash_content(head, _records([(KIND_TOOL, b"ab"), (KIND_MOVE, b"c")]))
    assert split != hash_content(head, _records([(KIND_TOOL, b"abMc")]))  # the length frames
    assert hash_content(head, _records([(KIND_TOOL, b"x")])) != hash_content(
        head, _records([(KIND_MOVE, b"x")])
    )  # the kind frames


def test_a_seeded_collection_has_the_content_hash_it_always_had(small: Path) -> None:
    assert Dataset.open(small).content_hash() == SMALL_CONTENT_HASH


def _other_cpu_paths() -> dict[str, str]:
    """Environment that makes this machine take other code paths in the libraries a collection
    runs through, as another CPU would: Intel IPP's SSE4.2 path (OpenCV's default on x86 is the
    best the CPU has), OpenCV's and numpy's SIMD dispatch above their baselines turned off,
    OpenBLAS's oldest x86-64 kernels."""
    env = {
        "OPENCV_IPP": "sse42",
        "OPENCV_CPU_DISABLE": "AVX512F,AVX512-SKX,AVX512-CLX,AVX512-ICL,AVX512-COMMON,AVX2,FMA3",
        "OPENCV_LOG_LEVEL": "ERROR",
        "OPENBLAS_CORETYPE": "Prescott",  # OpenBLAS's SSE3 kernels, no fused multiply-add
    }
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # another numpy layout: its SIMD stays on
        return env
    found = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    if found:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(found)
    return env


def test_a_seeded_collection_is_the_same_on_other_cpu_code_paths(tmp_path: Path) -> None:
    """The hash above must hold on every machine, not only the one it was pinned on: under IPP
    the distance transform's last bits depended on the CPU's code path, and so did the hash."""
    import os
    import subprocess
    import sys

    out, cfg = tmp_path / "other.tsd", tmp_path / "cfg.pickle"
    cfg.write_bytes(pickle.dumps(SMALL))  # the fixture's very settings
    script = (
        "import pickle, sys; from pathlib import Path\n"
        "from toolstudio.data.session import collect_dataset\n"
        "cfg = pickle.loads(Path(sys.argv[2]).read_bytes())\n"
        f"collect_dataset(Path(sys.argv[1]), tools={TOOLS}, seed=3, cfg=cfg, workers=1, "
        "progress=False)\n"
    )
    env = os.environ | _other_cpu_paths()
    subprocess.run(
        [sys.executable, "-c", script, str(out), str(cfg)], env=env, check=True, timeout=300
    )
    assert Dataset.open(out).content_hash() == SMALL_CONTENT_HASH
