import json
import subprocess
import sys

from vampo.cli import main


def test_help_lists_subcommands(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "selfcheck" in out


def test_python_dash_m_is_the_same_cli():
    r = subprocess.run([sys.executable, "-m", "vampo", "--help"], capture_output=True, text=True, check=True)
    assert "selfcheck" in r.stdout and "usage: vampo" in r.stdout


def test_selfcheck_json_rows_match_exact_moments(capsys):
    assert main(["selfcheck", "--samples", "40000", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["sampler"] for r in rows] == ["ode", "hybrid k=1", "hybrid k=5", "ancestral"]
    assert all(r["std_rel_err"] < 0.03 for r in rows)


def test_selfcheck_table(capsys):
    assert main(["selfcheck", "--samples", "40000"]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "hybrid k=1" in out
