"""The README's first Python example runs as written and shows what its comments say."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_example_runs(monkeypatch):
    monkeypatch.chdir(ROOT)
    text = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    d, f = namespace["d"], namespace["f"]
    assert (d.mode, d.reason) == ("project", "projected")
    shown = float(re.search(r"array\(\[(-?\d+\.\d+)\.\.\.\]\), 'project'", text).group(1))
    assert abs(d.command[0] - shown) < 1e-4
    assert f.counters == {"mode": {}, "reason": {}}  # the example ends with f.reset()
