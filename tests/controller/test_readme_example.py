"""The library example in services/controller/README.md runs as written and reaches its goal."""
import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "services" / "controller" / "README.md"


def test_the_readme_example_reaches_its_goal():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    script = next(b for b in blocks if "navigator.tick" in b)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(script, str(README), "exec"), {"__name__": "readme_example"})
    lines = out.getvalue().splitlines()
    assert lines[0] == "goal accepted", lines
    assert lines[-1].startswith("reached after"), lines
