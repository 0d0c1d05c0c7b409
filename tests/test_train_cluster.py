"""Training on a Dask cluster: shards, the merge tree, the wire, the same model, a lost worker.

Real parts: a twin recording, `rt-estimator train` in one process and on a LocalCluster of
two worker processes, and a `dask scheduler` with two `dask worker` processes on loopback
(one of which is killed mid-run).
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from rt_estimator.cli.main import main
from rt_estimator.core.model import load_model
from rt_estimator.core.readout import RidgeAccumulator
from rt_estimator.offline.segments import END, read_segments
from rt_estimator.offline.shards import DyadicTree, merge_sums, plan_windows, tree_nodes
from rt_estimator.offline.simulate import record_offline
from rt_estimator.plant.dataset import make_dataset
from rt_estimator.plant.schedule import Schedule

from .harness import free_port, wait_for

try:
    import distributed
except ImportError:  # the [cluster] extra; the dev extra (make test) installs it
    distributed = None
needs_dask = pytest.mark.skipif(
    distributed is None, reason="Dask distributed missing: pip install 'rt-estimator[cluster]'"
)

T0 = 1_700_000_000_000_000_000
CYCLES = Schedule(pairs=((14, 4), (18, 5), (9, 3), (16, 4)), repeats=1, pause_s=2.0)
TRAIN = ["--variant", "esn", "--units", "30", "--leak", "0.02,0.05", "--horizons", "1,12",
         "--shard-minutes", "0.25", "-q"]  # fmt: skip
"""Two candidates (no budget: the same candidates are tried however fast), 15 s shards."""


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "twin.mcap"
    record_offline(path, ["a", "b"], 90.0, seed=7, t0_ns=T0, schedules={"a": CYCLES, "b": CYCLES})
    return path


@pytest.fixture(scope="module")
def one_process(recording, tmp_path_factory):
    """The model one process writes (the default: no Dask)."""
    out = tmp_path_factory.mktemp("one") / "m.npz"
    assert main(["train", str(recording), "-o", str(out), *TRAIN]) == 0
    return load_model(out)


def test_one_process_imports_no_dask():
    code = ("import sys, rt_estimator.cli.main, rt_estimator.offline.training; "
            "print(sorted(m for m in ('dask', 'distributed') if m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_merge_tree_is_fixed_by_the_leaves_alone():
    # A merge that shows its shape: any split of the leaves into tasks, any order of their
    # nodes, gives the tree one process builds leaf by leaf.
    rng = np.random.default_rng(0)
    for n in [*range(1, 20), 33, 64, 100]:
        whole = DyadicTree(n, lambda a, b: f"({a}+{b})")
        for i in range(n):
            whole.add(0, i, str(i))
        for _ in range(5):
            cuts = (
                sorted(rng.choice(np.arange(1, n), size=min(n - 1, 3), replace=False))
                if n > 1
                else []
            )
            tree = DyadicTree(n, lambda a, b: f"({a}+{b})")
            parts = []
            for a, b in itertools.pairwise([0, *cuts, n]):
                task = DyadicTree(n, lambda a, b: f"({a}+{b})")
                for i in range(a, b):
                    task.add(0, i, str(i))
                assert sorted(task.nodes) == tree_nodes(n, a, b)
                parts += list(task.nodes.items())
            for (level, i), v in rng.permutation(np.array(parts, dtype=object)):
                tree.add(level, i, v)
            assert list(tree.nodes) == [(whole.top, 0)] and tree.root() == whole.root()
    # Never a chain: the depth is log2 of the leaves.
    assert whole.root().count("(") == 99 and max(
        d for d in itertools.accumulate(1 if c == "(" else -1 if c == ")" else 0
                                        for c in whole.root())) == 7  # fmt: skip


def test_a_window_of_a_recording_reads_as_the_whole_recording_does(recording, tmp_path):
    whole = list(read_segments(recording))
    windows = plan_windows(recording, 30.0)
    assert len(windows) == 3 and windows[0][0] == 0 and windows[-1][1] == END
    got = []
    for w in windows:
        part = list(read_segments(recording, window=w))
        assert all(w[0] <= s.opened_at < w[1] for s in part)
        got += part
    key = lambda s: (s.pouch, s.index)  # noqa: E731
    assert sorted(map(key, got)) == sorted(map(key, whole))
    by = {key(s): s for s in whole}
    for s in got:
        ref = by[key(s)]
        assert np.array_equal(s.local, ref.local) and np.array_equal(s.heater, ref.heater)
        assert s.calibration.rest_height_mm == ref.calibration.rest_height_mm
    # Every segment that opened before complete_before has been read by then.
    order = {key(s): k for k, s in enumerate(whole)}
    for k, s in enumerate(whole):
        assert all(order[key(t)] <= k for t in whole if t.opened_at < s.complete_before)
    # A .npy: windows of whole experiments, read alone.
    npy = tmp_path / "data.npy"
    make_dataset(npy, experiments=6, frames=300, pouches=1, seed=1)
    assert plan_windows(npy, 2 * 300 / 120) == [(0, 2), (2, 4), (4, END)]
    assert [s.index for s in read_segments(npy, window=(2, 4))] == [
        s.index for s in read_segments(npy) if 2 <= s.index < 4
    ]


@needs_dask
def test_sums_cross_the_wire_as_arrays_and_bytes_without_pickle():
    from distributed.protocol import deserialize, serialize

    from rt_estimator.offline.distributed import SERIALIZERS
    from rt_estimator.offline.shards import accumulators

    rng = np.random.default_rng(1)
    accs = [RidgeAccumulator(6, 3) for _ in range(2)]
    for acc in accs:
        acc.add(rng.normal(size=(50, 6)), rng.normal(size=(50, 3)))
    meta = b'{"seen":[]}'
    sums = [{**{f"c0.train.{k}": v for k, v in a.state().items()}, "meta": meta,
             "rests": np.zeros((0, 15)), "rest_heights": np.zeros(0)} for a in accs]  # fmt: skip
    header, frames = serialize(sums[0], serializers=SERIALIZERS, on_error="raise")
    kinds = {h["serializer"] for h in header["sub-headers"]}
    assert header["is-collection"] and kinds == {"dask"}  # arrays and bytes, not pickle
    back = deserialize(header, frames, deserializers=SERIALIZERS)
    assert back.keys() == sums[0].keys()
    assert all(np.array_equal(back[k], v) for k, v in sums[0].items() if k != "meta")
    # A merge of the sums is the merge of the accumulators, bit for bit.
    merged = accumulators(merge_sums(back, sums[1]))["c0.train"]
    direct = accs[0] + accs[1]
    assert np.array_equal(merged.gram, direct.gram) and merged.n_rows == 100
    assert np.array_equal(merged.solve(1e-3), direct.solve(1e-3))
    # Anything that would need pickle is refused rather than pickled.
    with pytest.raises(TypeError):
        serialize({"x": object()}, serializers=SERIALIZERS, on_error="raise")


@needs_dask
def test_two_workers_write_the_model_one_process_writes(recording, one_process, tmp_path,
                                                        capsys):  # fmt: skip
    out = tmp_path / "m.npz"
    loud = [a for a in TRAIN if a != "-q"]
    assert main(["train", str(recording), "-o", str(out), *loud, "--workers", "2"]) == 0
    # The progress bar counts shard tasks: 6 windows of 15 s in a run per worker (its rate
    # reads shard/s or, below one a second, s/shard).
    bars = re.findall(r"(\d+)/(\d+) \[[^\]]*(?:shard/s|s/shard)\]", capsys.readouterr().err)
    assert bars and bars[-1] == ("2", "2"), bars
    model = load_model(out)
    assert model.model_id == one_process.model_id
    assert np.array_equal(model.w_out, one_process.w_out)
    for key in ("segments", "intake", "rows", "frames", "beta_per_output", "data", "warnings"):
        assert model.provenance[key] == one_process.provenance[key], key
    assert model.provenance["warnings"]  # a short recording: the workers' counts said so too
    info, alone = model.provenance["search_info"], one_process.provenance["search_info"]
    for key in ("chosen", "persistence_val_nrmse_centre_z", "val_target_std_mm"):
        assert info[key] == alone[key], key
    assert same_choice(model) == same_choice(one_process)
    assert model.metrics == one_process.metrics  # the ARX baseline's sums too


def same_choice(model) -> list[tuple]:
    """What the choice rests on, per candidate: scores, modelled cost, chosen (not timings)."""
    return [(r["score"], r["val_nrmse_centre_z"], r["cost_model_us"], r.get("chosen"))
            for r in model.provenance["search"]]  # fmt: skip


@needs_dask
def test_the_serving_cost_tie_break_chooses_the_same_on_workers(recording, tmp_path):
    # N = 10 and N = 150 within 50 % of each other on validation: the cheaper one to serve
    # wins, in one process and on two workers alike.
    grid = ["--variant", "esn", "--units", "150,10", "--horizons", "1,12", "--tolerance", "0.5",
            "--shard-minutes", "0.25", "-q"]  # fmt: skip
    models = []
    for where, extra in (("one", []), ("two", ["--workers", "2"])):
        out = tmp_path / f"{where}.npz"
        assert main(["train", str(recording), "-o", str(out), *grid, *extra]) == 0
        models.append(load_model(out))
    one, two = models
    assert one.provenance["search_info"]["chosen"]["by"] == "serving cost"
    assert one.spec.n_units == 10
    assert two.model_id == one.model_id
    assert two.provenance["search_info"]["chosen"] == one.provenance["search_info"]["chosen"]
    assert same_choice(two) == same_choice(one)


@needs_dask
def test_bad_cluster_arguments_are_one_error_line(recording, tmp_path, capsys):
    out = tmp_path / "m.npz"
    port = free_port()  # nothing listens there
    rc = main(["train", str(recording), "-o", str(out), *TRAIN,
               "--scheduler", f"tcp://127.0.0.1:{port}"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and f"no Dask scheduler at tcp://127.0.0.1:{port}" in err and not out.exists()
    for bad in (["--workers", "0"], ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
                ["--shard-minutes", "0"]):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            main(["train", str(recording), "-o", str(out), *bad])
        assert e.value.code == 2
        assert capsys.readouterr().err.startswith("error: ")


@pytest.fixture
def dask_cluster():
    """`dask scheduler` and two `dask worker` processes (nannies) on loopback."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [subprocess.Popen([*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], **quiet)]  # fmt: skip
    for _ in range(2):
        procs.append(subprocess.Popen([*dask, "worker", address, "--host", "127.0.0.1",
                                       "--nthreads", "1", "--no-dashboard"], **quiet))  # fmt: skip
    client = None
    try:
        client = wait_for(lambda: _connect(address), timeout=60)
        client.wait_for_workers(2, timeout=60)
        yield address, client
    finally:
        if client is not None:
            client.close()
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _connect(address):
    try:
        return distributed.Client(address, timeout=2)
    except (OSError, TimeoutError):
        return None


@needs_dask
def test_a_worker_killed_mid_run_gives_the_same_model(recording, one_process, tmp_path,
                                                      dask_cluster):  # fmt: skip
    address, client = dask_cluster
    out = tmp_path / "m.npz"
    log = open(tmp_path / "train.log", "w")  # noqa: SIM115
    train = subprocess.Popen([sys.executable, "-m", "rt_estimator", "train", str(recording),
                              "-o", str(out), *TRAIN, "--scheduler", address],
                             stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
    try:
        busy = wait_for(lambda: next(((w, ks) for w, ks in client.processing().items()
                                      if any(str(k).startswith("shard-") for k in ks)),
                                     None), timeout=120)  # fmt: skip
        assert busy, "no shard task started"
        worker, keys = busy
        victim = client.run(os.getpid, workers=[worker])[worker]
        os.kill(victim, signal.SIGKILL)  # its nanny starts a new worker; Dask reruns its tasks
        assert train.wait(300) == 0, (tmp_path / "train.log").read_text()[-3000:]
    finally:
        if train.poll() is None:
            train.kill()
        log.close()
    shard = next(str(k) for k in keys if str(k).startswith("shard-"))
    story = client.story(shard)
    assert sum(1 for s in story if s[2] == "processing") >= 2, "the killed task was not rerun"
    model = load_model(out)
    assert model.model_id == one_process.model_id
    assert np.array_equal(model.w_out, one_process.w_out)
    for key in ("segments", "intake", "rows", "frames"):  # every frame counted once
        assert model.provenance[key] == one_process.provenance[key], key
