"""One training over two processes (``--distributed``, CPU collectives through gloo on the loopback
address): the same results as one process training all seeds, process 0 alone writes the run
directory, a killed process stops the other with one line (not a hang) and leaves the newest
checkpoint intact, and the run resumes with the same process count only.

Each process is a real ``python -m pemjax`` command line (``conftest.start_cli``); the kill is a
host-loop event of the killed process (SIGKILL of itself right after a checkpoint), as in the
reliability tests. All processes share one persistent compilation cache, so the two-process
program compiles once for the whole module."""
import json
import os
import signal
import socket
import time
from pathlib import Path

import flax.serialization
import jax
import numpy as np
import pytest

from conftest import start_cli
from pemjax.host import checkpoint as ckpt
from pemjax.cli import main as cli_main

SMALL = {"num_envs": 4, "rollout_len": 10, "eval_every": 2, "eval_episodes": 2, "hidden": [16],
         "ppo_epoch": 2, "num_minibatch": 2, "critic_epoch": 1, "checkpoint_every": 2}
# happo draws a fresh agent order every iteration from each run's key: 6 iterations, 3 chunks
ARGS = ["train", "--env", "spread", "--algo", "pem_happo", "--steps", "240", "--no-progress", "--no-plot",
        *[f"--set={k}={json.dumps(v)}" for k, v in SMALL.items()]]
#: seconds the survivor of a kill may take to stop: the rest of its chunk (well under a second
#: here) plus start-up noise; a hang would run into the test's own timeout instead
STOP_WITHIN_S = 60


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_group(out: Path, cache: Path, seeds: int, n: int = 2, kill: dict = None, resume: Path = None,
                 progress: bool = False):
    """``n`` processes of one distributed run (``kill``: {process id: event})."""
    port, kill = _port(), kill or {}
    extra = ["--resume", str(resume)] if resume else []
    args = ARGS if not progress else [a for a in ARGS if a != "--no-progress"]
    return [start_cli(args + ["--seeds", str(seeds), "--out", str(out), *extra, "--distributed",
                              "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                              "--process-id", str(i), "--heartbeat-timeout", "20"],
                      cache, kill=kill.get(i, ""), production=False) for i in range(n)]


def _wait(procs, timeout: float = 600):
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=timeout)
        out.append((p.returncode, stdout, stderr))
    return out


def _only_run(root: Path) -> Path:
    (run,) = [p for p in root.iterdir() if p.is_dir()]
    return run


def _params(run: Path):
    return flax.serialization.msgpack_restore((run / "params.msgpack").read_bytes())


def _assert_stopped_after_coordinator_died(rc: int, err: str, needle: str) -> None:
    """When process 0 (the coordinator) is gone, a survivor stops one of two ways, whichever comes
    first: our one line (status 4, its collective failed) or JAX's coordination client, which sees
    the coordinator's connection close and aborts the process with its own message (SIGABRT)."""
    if rc == 4:
        assert needle in _last_error(err), err[-3000:]
    else:
        assert rc == -signal.SIGABRT and "another task died" in err, (rc, err[-3000:])


def _last_error(stderr: str) -> str:
    lines = [l for l in stderr.strip().splitlines() if l.startswith("pemjax: error:")]
    assert lines, stderr[-3000:]
    return lines[-1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("distributed")
    cache = tmp / "cache"
    out = {}
    # one process training all 4 seeds, and (at the same time: separate outputs and caches) one
    # process with two emulated devices over several chunks, the single-node multi-device case
    one = start_cli(ARGS + ["--seeds", "4", "--out", str(tmp / "one")], cache, production=False)
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=2".strip()
    try:
        devices = start_cli(ARGS + ["--seeds", "4", "--out", str(tmp / "devices")], tmp / "cache_devices",
                            production=False)
    finally:
        os.environ["XLA_FLAGS"] = flags
    for name, (rc, _, stderr) in zip(("one", "devices"), _wait([one, devices])):
        assert rc == 0, stderr[-3000:]
        out[name] = _only_run(tmp / name)
    # two processes of 2 seeds each, uninterrupted, with the (non-interactive) progress lines
    res = _wait(_start_group(tmp / "two", cache, 4, progress=True))
    assert [r[0] for r in res] == [0, 0], [r[2][-3000:] for r in res]
    out["two"], out["two_stdout"], out["two_stderr"] = _only_run(tmp / "two"), [r[1] for r in res], [r[2] for r in res]
    # one process dies right after the first checkpoint: the other must stop on its own (process
    # 1 = a worker; process 0 = the coordinator as well)
    out["kill"] = {}
    for victim in (0, 1):
        procs = _start_group(tmp / f"kill{victim}", cache, 4, kill={victim: "checkpoint:1"})
        rc_v, _, _ = _wait(procs[victim:victim + 1])[0]
        t_kill = time.monotonic()
        rc_s, _, err_s = _wait(procs[1 - victim:2 - victim], timeout=STOP_WITHIN_S + 60)[0]
        run = _only_run(tmp / f"kill{victim}")
        out["kill"][victim] = {"rc": (rc_v, rc_s), "stop_s": time.monotonic() - t_kill, "err": err_s,
                               "ckpts": ckpt.valid_iterations(run / "checkpoints")}
        ckpt.verify(run / "checkpoints", 2)   # intact (raises otherwise); the resume below prunes it
    out["kill_run"] = run
    # resuming with another process count is refused; with two, it finishes
    p = start_cli(["train", "--resume", str(run), "--no-progress", "--no-plot"], cache, production=False)
    out["resume_one"] = p.communicate(timeout=600) + (p.returncode,)
    res = _wait(_start_group(tmp / "unused", cache, 4, resume=run))
    assert [r[0] for r in res] == [0, 0], [r[2][-3000:] for r in res]
    out["resumed_stdout"] = res[0][1]
    return out


@pytest.mark.integration
def test_two_processes_equal_one(runs):
    one, two = runs["one"], runs["two"]
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (one, two))
    assert sb["processes"] == 2 and sb["devices"] == 2 and sa["processes"] == 1
    for key in ("final_eval_return_per_seed", "final_eval_return_mean", "final_eval_return_std"):
        np.testing.assert_allclose(sb[key], sa[key], rtol=1e-5, atol=1e-5, err_msg=key)
    pa, pb = jax.tree_util.tree_leaves(_params(one)), jax.tree_util.tree_leaves(_params(two))
    assert len(pa) == len(pb) and all(a.shape == b.shape and a.shape[0] == 4 for a, b in zip(pa, pb))
    for a, b in zip(pa, pb):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    # every (iteration, seed) once in process 0's metrics.jsonl, with the one-process values
    rows = {d: sorted((json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()),
                      key=lambda r: (r["iteration"], r["seed"])) for d in (one, two)}
    assert [(r["iteration"], r["seed"]) for r in rows[two]] == [(i, s) for i in range(1, 7) for s in range(4)]
    for ra, rb in zip(rows[one], rows[two]):
        assert ra.keys() == rb.keys()
        for key in ra:    # every metric and evaluation of every (iteration, seed); null = no episode ended
            a, b = (np.array(r[key], dtype=float) if r[key] is not None else np.nan for r in (ra, rb))
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5, equal_nan=True, err_msg=key)


@pytest.mark.integration
def test_two_devices_of_one_process_equal_one(runs):
    """Seeds sharded over two local devices through every chunk (each chunk's output state is the
    next chunk's input, on the same sharding)."""
    s = json.loads((runs["devices"] / "summary.json").read_text())
    assert s["devices"] == 2 and s["processes"] == 1 and s["chunks"] == 3
    for a, b in zip(jax.tree_util.tree_leaves(_params(runs["one"])), jax.tree_util.tree_leaves(_params(runs["devices"]))):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.integration
def test_only_process_zero_writes_and_reports(runs, tmp_path):
    two = runs["two"]
    assert sorted(p.name for p in two.parent.iterdir()) == [two.name]      # one run directory
    assert {p.name for p in two.iterdir()} == {"config.json", "metrics.jsonl", "checkpoints", "summary.json",
                                               "params.msgpack"}
    assert not [p for p in two.rglob(".*.tmp*")]                           # no half-written file
    main, other = (s.strip().splitlines()[-1] for s in runs["two_stdout"])
    assert main.startswith("done: spread/pem_happo 4 seeds") and "final eval team return" in main
    assert other == f"done: process 1 of 2 | {two}"
    # progress: process 0 reports every iteration once (from each chunk's gathered metrics), process 1 nothing
    lines = [[l for l in err.splitlines() if l.startswith("spread/pem_happo x4: iteration")]
             for err in runs["two_stderr"]]
    assert [l.split(" | ")[0] for l in lines[0]] == [f"spread/pem_happo x4: iteration {i}/6 ({100 * i // 6}%)"
                                                     for i in range(1, 7)], lines[0]
    assert lines[1] == []
    # the checkpoints: written by both processes, each verifiable, the manifest says so
    assert ckpt.valid_iterations(two / "checkpoints") == [4, 6]
    ckpt.verify(two / "checkpoints", 6)
    assert ckpt.processes_of(two / "checkpoints", 6) == 2


@pytest.mark.integration
@pytest.mark.parametrize("victim", [0, 1])
def test_killed_process_stops_the_other_with_one_line(runs, victim):
    k = runs["kill"][victim]
    assert k["rc"][0] == -signal.SIGKILL and k["stop_s"] < STOP_WITHIN_S, (k["rc"], k["stop_s"], k["err"][-3000:])
    assert k["ckpts"] == [2]   # the checkpoint both wrote before the kill is intact (verified by the fixture)
    if victim == 0:
        _assert_stopped_after_coordinator_died(k["rc"][1], k["err"], "another process of this distributed run stopped")
        return
    assert k["rc"][1] == 4, (k["rc"], k["err"][-3000:])
    err = _last_error(k["err"])
    assert f"process {1 - victim}: another process of this distributed run stopped" in err, err
    assert "newest checkpoint" in err and "--resume" in err, err
    # the checkpoint both wrote before the kill is intact (verified by the fixture); nothing newer counts
    assert k["ckpts"] == [2]


@pytest.mark.integration
def test_resume_needs_the_same_process_count_and_then_equals_uninterrupted(runs):
    stdout, stderr, rc = runs["resume_one"]
    assert rc == 2, stderr[-3000:]
    err = _last_error(stderr)
    assert "written by 2 processes but this run has 1" in err and "resume it with 2 processes" in err, err
    assert "resumed at iteration 2" in runs["resumed_stdout"].strip().splitlines()[-1]
    run = runs["kill_run"]
    assert ckpt.valid_iterations(run / "checkpoints") == [4, 6]
    for a, b in zip(jax.tree_util.tree_leaves(_params(runs["one"])), jax.tree_util.tree_leaves(_params(run))):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert sorted((r["iteration"], r["seed"]) for r in rows) == [(i, s) for i in range(1, 7) for s in range(4)]


@pytest.mark.integration
def test_runs_not_dividing_over_processes_is_one_line(tmp_path):
    res = _wait(_start_group(tmp_path / "x", tmp_path / "cache", 3))
    for rc, _, err in res:
        assert rc == 2, err[-3000:]
        assert "3 runs (seeds x sweep points) do not divide over the 2 devices of 2 processes" in _last_error(err)
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


@pytest.mark.integration
def test_a_process_failing_on_its_own_stops_the_others(tmp_path):
    """Process 0 cannot create the run directory (``--out`` is a file): it exits at once with its
    own error, and process 1, waiting for the directory's name, stops with one line."""
    (tmp_path / "file").write_text("not a directory")
    procs = _start_group(tmp_path / "file", tmp_path / "cache", 4)
    t0 = time.monotonic()
    (rc0, _, err0), (rc1, _, err1) = _wait(procs, timeout=STOP_WITHIN_S + 60)
    assert time.monotonic() - t0 < STOP_WITHIN_S
    assert rc0 == 1 and "NotADirectoryError" in err0, (rc0, err0[-3000:])
    _assert_stopped_after_coordinator_died(rc1, err1, "process 1: another process of this distributed run stopped "
                                                      "during start-up")


@pytest.mark.parametrize("argv,needle", [
    (["--coordinator", "127.0.0.1:1"], "--coordinator only applies to a distributed run; add --distributed"),
    (["--distributed", "--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"],
     "coordinator address 'nohost' is not HOST:PORT"),
    (["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
     "process id 2 is out of range for 2 processes"),
    (["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "0", "--process-id", "0"],
     "number of processes 0 must be at least 1"),
    (["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "0",
      "--heartbeat-timeout", "0"], "heartbeat timeout 0 s must be at least 1 s"),
])
def test_bad_distributed_settings_are_one_line(argv, needle, capsys, tmp_path):
    assert cli_main(["train", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "o").exists()


def test_env_variables_name_the_process(monkeypatch):
    from pemjax.host import distributed as dist
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(dist.DistributedError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        dist.initialize("127.0.0.1:1")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "5")
    with pytest.raises(dist.DistributedError, match="process id 5 is out of range for 2 processes"):
        dist.initialize("127.0.0.1:1")


@pytest.mark.slow
def test_sweep_over_two_processes_equals_one(tmp_path):
    """Sweep points x seeds share the run axis: a 2-point sweep of 2 seeds over two processes."""
    sweep = ["--sweep", "pem.beta=0.5,0.9"]
    p = start_cli(ARGS + ["--seeds", "2", "--out", str(tmp_path / "one"), *sweep], tmp_path / "c", production=False)
    _, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr[-3000:]
    port = _port()
    procs = [start_cli(ARGS + ["--seeds", "2", "--out", str(tmp_path / "two"), *sweep, "--distributed",
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                       tmp_path / "c", production=False) for i in range(2)]
    assert [r[0] for r in _wait(procs)] == [0, 0]
    one, two = _only_run(tmp_path / "one"), _only_run(tmp_path / "two")
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (one, two))
    for pa, pb in zip(sa["sweep_points"], sb["sweep_points"]):
        assert pa["values"] == pb["values"]
        np.testing.assert_allclose(pb["final_eval_return_per_seed"], pa["final_eval_return_per_seed"],
                                   rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(_params(one)), jax.tree_util.tree_leaves(_params(two))):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("victim", [0, 1])
def test_process_killed_while_the_other_computes_stops_it_within_the_heartbeat(tmp_path, victim):
    """The survivor is inside a long chunk (no collective to fail): JAX's coordination service
    ends it within the heartbeat timeout (its own message, SIGABRT); the checkpoint stays valid."""
    heartbeat = 5
    # default spread config, 1 seed per process: chunks of 60 iterations take ~20 s here
    argv = ["train", "--env", "spread", "--algo", "happo", "--seeds", "2", "--steps", "480000", "--no-progress",
            "--no-plot", "--set", "checkpoint_every=60", "--set", "eval_every=20", "--out", str(tmp_path / "r")]
    port = _port()
    procs = [start_cli(argv + ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                               "--process-id", str(i), "--heartbeat-timeout", str(heartbeat)],
                       tmp_path / "c", kill="checkpoint:1" if i == victim else "", production=False)
             for i in range(2)]
    assert _wait(procs[victim:victim + 1])[0][0] == -signal.SIGKILL
    t_kill = time.monotonic()
    rc, _, err = _wait(procs[1 - victim:2 - victim], timeout=120)[0]
    stop_s = time.monotonic() - t_kill
    assert rc == -signal.SIGABRT, (rc, err[-3000:])
    assert stop_s < heartbeat + 10, stop_s
    assert "another task died" in err, err[-3000:]
    run = _only_run(tmp_path / "r")
    assert ckpt.valid_iterations(run / "checkpoints") == [60]
    ckpt.verify(run / "checkpoints", 60)


def test_only_lost_peers_become_peer_lost(monkeypatch):
    """What the runtime says when the other side is gone becomes ``PeerLost`` (one line naming the
    fix); a process's own failure (a full disk) passes through unchanged."""
    from pemjax.host import distributed as dist
    monkeypatch.setattr(dist, "processes", lambda: 2)
    gloo = ValueError("UNKNOWN: Gloo AllGather failed: [external/gloo/gloo/transport/tcp/pair.cc:547] "
                      "Connection closed by peer [127.0.0.1]:19348\nmore")
    with pytest.raises(dist.PeerLost, match=r"stopped during chunk 3's metrics \(UNKNOWN: Gloo AllGather failed.*"
                                            r"resume with `--resume /r` on all 2 processes"):
        with dist.collective("chunk 3's metrics", "/r"):
            raise gloo
    with pytest.raises(OSError, match="No space left on device"):
        with dist.collective("chunk 3's checkpoint", "/r"):
            raise OSError(28, "No space left on device")
