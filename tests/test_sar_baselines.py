"""The SAR baseline command (experiments/sar_baselines.py): table printed, bad input is one line with exit 2."""
from sar_baselines import main


def test_baselines_table(capsys):
    assert main(["--env", "sar", "--episodes", "4"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {l.split("|")[1].strip(): l for l in out if l.startswith("| scripted") or l.startswith("| random")}
    assert set(rows) == {"scripted", "random"}
    norm = {k: float(v.split("|")[2].split("±")[0]) for k, v in rows.items()}
    assert 0.0 <= norm["random"] <= 1.0 and 0.0 <= norm["scripted"] <= 1.0


def test_baselines_bad_input(capsys):
    assert main(["--env", "spread"]) == 2
    assert main(["--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("sar baselines: error:") for e in err)
