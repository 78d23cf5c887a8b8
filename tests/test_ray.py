"""`--ray`: collection and evaluation as Ray tasks on a real local Ray cluster (2 CPUs).

The claims: the same seed gives the same dataset (content hash) and the same evaluate.json
(every number; only wall times differ) as the run in one process, whatever order the tasks
finish in; a task that fails is retried, and one that keeps failing is reported with its
error while the others' work is kept.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'toolstudio[ray]'")

from toolstudio.checkpoint import save_checkpoint  # noqa: E402
from toolstudio.cli import main  # noqa: E402
from toolstudio.config import DEFAULT_RIG  # noqa: E402
from toolstudio.data.dataset import Dataset  # noqa: E402
from toolstudio.evaluate.pool import ordered_map  # noqa: E402
from toolstudio.scale.ray_pool import PoolError, RayPool, Resources  # noqa: E402

SMALL = ["--c-changed", "2", "--c-unchanged", "1", "--c-seq", "2", "--max-attempts", "60"]
LATERAL = """name = "tiny"
[[task]]
name = "a"
start = [-0.08, 0.38]
target = [0.08, 0.38]
"""


@pytest.fixture(scope="session")
def cluster():
    """One local Ray cluster for the whole session; the commands find it and leave it running."""
    # the helpers below run inside Ray workers, which cannot import this test module
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _collect(out: Path, *extra: str) -> int:
    argv = ["collect", "--out", str(out), "--tools", "5", "--seed", "11", "--no-progress"]
    return main([*argv, *SMALL, *extra])


def test_collect_on_ray_gives_the_one_process_dataset(cluster, tmp_path, capsys) -> None:
    assert _collect(tmp_path / "local.tsd", "--workers", "1") == 0
    assert _collect(tmp_path / "ray.tsd", "--workers", "3", "--ray") == 0
    with Dataset.open(tmp_path / "local.tsd") as a, Dataset.open(tmp_path / "ray.tsd") as b:
        assert b.content_hash() == a.content_hash()
        assert b.n_tools == 5 and "shard" not in b.header
    summary = json.loads((tmp_path / "ray.tsd.summary.json").read_text())
    assert summary["workers"] == 3 and summary["tools"] == 5
    assert not (tmp_path / "ray.tsd.parts").exists()  # merged, the parts are gone


def test_a_failing_shard_is_reported_and_the_others_are_kept(cluster, tmp_path, capsys) -> None:
    out = tmp_path / "sim.tsd"
    parts = tmp_path / "sim.tsd.parts"
    (parts / "part-1-of-2.tsd").mkdir(parents=True)  # shard 1 cannot write its file
    capsys.readouterr()
    argv = ["--workers", "2", "--ray", "--ray-retries", "1", "--resume"]
    assert _collect(out, *argv) == 1
    err = capsys.readouterr().err
    assert "1 of 2 Ray task(s) failed after 1 retry: shard 1/2:" in err
    assert "continue with --resume" in err and "Traceback" not in err
    assert not out.exists()
    with Dataset.open(parts / "part-0-of-2.tsd") as part:  # shard 0's work is not lost
        assert part.n_tools == 3 and part.header["shard"] == {"index": 0, "count": 2}
    # the cause removed, --resume finishes the missing part and merges
    (parts / "part-1-of-2.tsd").rmdir()
    assert _collect(out, *argv) == 0
    assert _collect(tmp_path / "local.tsd", "--workers", "1") == 0
    with Dataset.open(out) as a, Dataset.open(tmp_path / "local.tsd") as b:
        assert a.content_hash() == b.content_hash()


def _no_walls(x):
    """evaluate.json without its wall times (the one thing scheduling may change)."""
    if isinstance(x, dict):
        return {k: _no_walls(v) for k, v in x.items() if "wall" not in k}
    if isinstance(x, list):
        return [_no_walls(v) for v in x]
    return x


def test_evaluate_on_ray_writes_the_local_evaluate_json(
    cluster, tmp_path, untrained_toolnet
) -> None:
    model = save_checkpoint(tmp_path / "m.pt", untrained_toolnet(0), DEFAULT_RIG, {"note": "test"})
    layout = tmp_path / "tiny.toml"
    layout.write_text(LATERAL)
    argv = ["evaluate", str(layout), "--model", str(model), "--random-tools", "2"]
    argv += ["--trials", "2", "--seed", "3", "--batch", "4", "--iters", "2"]
    argv += ["--rounds", "1", "--verify", "1", "--oracle-budget", "6", "--device", "cpu"]
    argv += ["--allow-failure", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "local")]) == 0
    assert main([*argv, "--out", str(tmp_path / "ray"), "--ray"]) == 0
    local = json.loads((tmp_path / "local" / "evaluate.json").read_text())
    on_ray = json.loads((tmp_path / "ray" / "evaluate.json").read_text())
    assert [e["method"] for e in on_ray["tasks"][0]["random"]] == ["random:a", "random:b"]
    assert "oracle" in on_ray["tasks"][0] and list(on_ray["tools"]) == ["toolstudio:a"]
    assert _no_walls(on_ray) == _no_walls(local)


class _FlakyOnce:
    """Fails the first time it sees an item whose marker file does not exist yet."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def __call__(self, item: int) -> int:
        if item == 13:
            raise ValueError("item 13 is unlucky")
        marker = self.folder / f"seen-{item}"
        if item == 2 and not marker.exists():
            marker.touch()
            raise RuntimeError("a worker's first try failed")
        return item * item


def test_a_task_that_raises_is_retried_then_reported_not_dropped(cluster, tmp_path) -> None:
    lines: list[str] = []
    pool = RayPool(cluster, Resources(num_cpus=1), max_retries=1, log=lines.append)
    fn = _FlakyOnce(tmp_path)
    assert pool.map(fn, [1, 2, 3], ["one", "two", "three"]) == [1, 4, 9]  # 2 retried, kept
    assert (tmp_path / "seen-2").exists() and len(lines) == 3
    with pytest.raises(PoolError) as err:
        pool.map(fn, [3, 13, 4], ["three", "thirteen", "four"])
    assert err.value.failures == [("thirteen", "ValueError: item 13 is unlucky")]
    assert "1 of 3 Ray task(s) failed after 1 retry" in str(err.value)
    assert any("thirteen: FAILED (ValueError: item 13 is unlucky)" in line for line in lines)


def _square_slowly(x: int) -> int:
    time.sleep(0.05 * (x % 3))  # finish out of order
    return x * x


def test_the_ordered_map_on_ray_keeps_the_item_order_and_stops_early(cluster) -> None:
    pool = RayPool(cluster, log=lambda _line: None)
    seen: list[int] = []
    got = ordered_map(_square_slowly, range(7), 3, on_done=lambda x, _r: seen.append(x), ray=pool)
    assert list(got) == [x * x for x in range(7)] and sorted(seen) == list(range(7))
    # a consumer that stops early (a full suite) starts no more than `workers` items ahead
    seen.clear()
    stream = ordered_map(_square_slowly, iter(range(1000)), 2, lambda x, _r: seen.append(x), pool)
    assert [next(stream) for _ in range(3)] == [0, 1, 4]
    stream.close()
    assert max(seen) <= 4


def test_a_task_no_node_could_run_is_refused_not_waited_for(cluster, tmp_path, capsys) -> None:
    out = tmp_path / "x.tsd"
    assert _collect(out, "--ray", "--ray-cpus", "3") == 2  # the cluster's one node has 2
    assert "asks for 3 CPU(s) (--ray-cpus) but its largest node has 2" in capsys.readouterr().err
    layout = tmp_path / "tiny.toml"
    layout.write_text(LATERAL)
    argv = ["evaluate", str(layout), "--out", str(tmp_path / "e"), "--device", "cpu"]
    assert main([*argv, "--ray", "--ray-gpus", "0.5"]) == 2
    assert "GPU(s) (--ray-gpus) but it has none" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "e" / "evaluate.json").exists()


def test_ray_options_refused_before_any_work(tmp_path, capsys) -> None:
    layout = tmp_path / "tiny.toml"
    layout.write_text(LATERAL)
    out = tmp_path / "out"
    # `--ray` takes an optional ADDRESS: a layout path after it is named, not taken for one
    assert main(["evaluate", "--ray", str(layout), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is not a Ray address" in err and "Traceback" not in err
    assert main(["collect", "--out", str(tmp_path / "x.tsd"), "--ray", "--shard", "0/2"]) == 2
    assert "drop --shard" in capsys.readouterr().err
    assert main(["collect", "--out", str(tmp_path / "x.tsd"), "--ray", "--ray-cpus", "0"]) == 2
    assert "--ray-cpus must be more than 0" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "x.tsd").exists()
