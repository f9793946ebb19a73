"""The README's Python API snippet runs as written (from a TOML file to a LabResult and pandas tables)."""
import os
import re

import numpy as np

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _python_blocks():
    text = open(os.path.join(ROOT, "README.md")).read()
    api = text[text.index("## Python API"):]
    return re.findall(r"```python\n(.*?)```", api, flags=re.S)


def test_readme_toml_to_results_snippet(tmp_path, monkeypatch, capsys):
    code = _python_blocks()[0]
    assert "wf.run_lab(" in code and "wf.read_history(" in code
    os.symlink(os.path.abspath(os.path.join(ROOT, "examples")), tmp_path / "examples")
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(code, "README.md", "exec"), ns)
    result, history, events = ns["result"], ns["history"], ns["events"]
    assert result.complete and result.test == "bd"
    # the summary and the tables agree: bts = 2 P_max / (pi D), one event row per broken joint
    D = result.config["test"]["diameter"]
    assert result.bts == np.float64(2 * history["platen_force"].max() / (np.pi * D))
    assert len(events) == result.broken_joints["total"] == result.crack_events
    assert history.attrs["units"]["platen_force"] == "N/m" and "compression positive" in history.attrs["sign_convention"]
    assert (tmp_path / "runs" / "bd_coarse" / "summary.json").exists()
    assert "MPa" in capsys.readouterr().out
