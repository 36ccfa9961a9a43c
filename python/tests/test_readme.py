"""README's Python quickstart runs as written and prints what README shows."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[2] / "README.md"


def test_readme_from_python_runs(capsys):
    text = README.read_text()
    section = text.split("## Quickstart: Python", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) == 5, code
    exec(compile(code, "README.md", "exec"), {})
    printed = capsys.readouterr().out
    shown = re.search(r"prints\n\n```text\n(.*?)```", section, re.S).group(1)
    assert printed == shown, f"README shows\n{shown}but the code prints\n{printed}"


def test_the_package_readme_trains_from_arrays(tmp_path, monkeypatch):
    """python/README.md's training example runs as written (in a scratch directory) and does
    what it says: the model has the arrays' three modes and samples 100 rows of each."""
    text = (README.parent / "python" / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    code = next(b for b in blocks if "dmc.train(" in b)
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(code, "python/README.md", "exec"), scope)
    assert scope["run"]["output"] == "three.safetensors" and (tmp_path / "three.loss.csv").exists()
    assert scope["out"]["samples"].shape == (300, 2)
    assert scope["out"]["modes"].tolist() == [0] * 100 + [1] * 100 + [2] * 100
