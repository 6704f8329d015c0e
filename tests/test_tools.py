"""The researcher's tools around a run: TensorBoard and W&B logs equal to metrics.jsonl,
`pemjax compare`, and the short progress log of a non-interactive run. One tiny CLI training
(20 iterations, 2 seeds) with both loggers on serves every check."""
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from pemjax.cli import main as cli_main

TINY = {"num_envs": 4, "rollout_len": 10, "eval_every": 5, "eval_episodes": 2, "hidden": [16], "ppo_epoch": 1,
        "num_minibatch": 1, "critic_epoch": 1}
ARGS = ["train", "--env", "spread", "--algo", "pem_happo", "--seeds", "2", "--steps", "800", "--no-plot",
        *[f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]]


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    pytest.importorskip("tensorboardX")
    pytest.importorskip("wandb")
    out = tmp_path_factory.mktemp("tools")
    capture = pytest.MonkeyPatch()
    capture.setenv("WANDB_SILENT", "true")
    import contextlib
    import io
    err = io.StringIO()
    with contextlib.redirect_stderr(err):   # not a terminal: the one-line-per-tenth progress log
        rc = cli_main(ARGS + ["--out", str(out), "--log", "tensorboard", "--log", "wandb"])
    capture.undo()
    assert rc == 0, err.getvalue()[-2000:]
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return {"run": run, "rows": rows, "stderr": err.getvalue()}


def test_non_interactive_progress_is_a_line_per_tenth(logged_run):
    lines = [l for l in logged_run["stderr"].splitlines() if "iteration" in l and "spread/pem_happo" in l]
    assert 8 <= len(lines) <= 11, lines
    assert lines[-1].startswith("spread/pem_happo x2: iteration 20/20 (100%) | steps/s ")
    assert "\r" not in logged_run["stderr"]   # no bar redraws


def test_tensorboard_events_equal_metrics_jsonl(logged_run):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, rows = logged_run["run"], logged_run["rows"]
    for seed in (0, 1):
        acc = EventAccumulator(str(run / "tensorboard" / f"seed_{seed}"))
        acc.Reload()
        mine = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["iteration"])
        for tag in ("critic_loss", "actor_objective", "pem_term", "entropy_per_agent/agent_2", "eval_return"):
            events = acc.Scalars(tag)
            key, agent = (tag.split("/agent_") + [None])[:2]
            want = [(r["env_steps"], r[key] if agent is None else r[key][int(agent)]) for r in mine if key in r]
            assert [e.step for e in events] == [s for s, _ in want], tag
            np.testing.assert_allclose([e.value for e in events], [v for _, v in want], rtol=1e-6, err_msg=tag)


def _wandb_records(path: Path):
    """The protobuf records of a W&B transaction log: a 7-byte header, then LevelDB-style log
    blocks of 32 KiB whose chunks carry a 7-byte header (checksum, length, type: 1 full, 2 first,
    3 middle, 4 last)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, parts, out = 7, 32768, b"", []
    while pos + 7 <= len(data):
        room = block - pos % block
        if room < 7:   # the rest of the block is padding
            pos += room
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 0 and length == 0:
            continue
        parts += chunk
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(parts)
            out.append(rec)
            parts = b""
    return out


def test_wandb_offline_run_holds_the_seed_means(logged_run):
    run, rows = logged_run["run"], logged_run["rows"]
    (log,) = list((run / "wandb").glob("offline-run-*/run-*.wandb"))
    history = []
    for rec in _wandb_records(log):
        if rec.WhichOneof("record_type") == "history":
            history.append({(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in rec.history.item})
    by_step = {h["_step"]: h for h in history}
    for it in range(1, 21):
        mine = [r for r in rows if r["iteration"] == it]
        h = by_step[mine[0]["env_steps"]]
        assert h["critic_loss/mean"] == pytest.approx(np.mean([r["critic_loss"] for r in mine]), rel=1e-6)
        assert h["critic_loss/max"] == pytest.approx(max(r["critic_loss"] for r in mine), rel=1e-6)
        if "eval_return" in mine[0]:
            assert h["eval_return/mean"] == pytest.approx(np.mean([r["eval_return"] for r in mine]), rel=1e-6)


def test_compare_table_figure_and_refusals(logged_run, tmp_path, capsys):
    run = logged_run["run"]
    other = tmp_path / "other"
    rc = cli_main(ARGS + ["--out", str(other), "--seed", "7", "--no-progress"])
    assert rc == 0
    (other_run,) = [p for p in other.iterdir() if p.is_dir()]
    capsys.readouterr()
    fig = tmp_path / "cmp.png"
    assert cli_main(["compare", str(run), str(other_run), "--out", str(fig)]) == 0
    out = capsys.readouterr().out.splitlines()
    table = [l for l in out if l.startswith(f"| {run.name}") or l.startswith(f"| {other_run.name}")]
    assert len(table) == 4 and table[0].endswith("| — |") and fig.stat().st_size > 0
    finals = [r["eval_return"] for r in logged_run["rows"] if r["iteration"] == 20]
    assert f"{np.mean(finals):.2f} ±" in table[0]
    # the reliability table: the first run's metrics over its seeds' curves, the other's difference
    from pemjax.analysis.stats import RELIABILITY, mean_ci95
    evals = sorted((r["seed"], r["iteration"], r["eval_return"]) for r in logged_run["rows"] if "eval_return" in r)
    seeds = sorted({s for s, _, _ in evals})
    curve = np.array([[v for s, _, v in evals if s == seed] for seed in seeds])
    cells = table[2].split(" | ")
    for k, f in enumerate(RELIABILITY.values()):
        m, c = mean_ci95(f(curve))
        assert cells[1 + 2 * k] == f"{m:.2f} ± {c:.2f}" and cells[2 + 2 * k].startswith("—")
    assert table[3].count("[") == 3
    # another step budget or environment is refused, one line, exit 2
    bad = tmp_path / "bad"
    shutil.copytree(other_run, bad)
    cfg = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps({**cfg, "total_steps": 1600}))
    assert cli_main(["compare", str(run), str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "step budget" in err[0]
    assert cli_main(["compare", str(run), str(tmp_path / "nope")]) == 2
    assert "is missing" in capsys.readouterr().err


def test_missing_logger_extra_is_a_one_line_error(monkeypatch, tmp_path, capsys):
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboardX" else real(name, *a))
    assert cli_main(ARGS + ["--out", str(tmp_path / "x"), "--log", "tensorboard"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[tensorboard] extra" in err[0] and not (tmp_path / "x").exists()
    assert cli_main(ARGS + ["--out", str(tmp_path / "x"), "--log", "mlflow"]) == 2
    assert "unknown" in capsys.readouterr().err
