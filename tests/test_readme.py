import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.parametrize("marker", ["readme-example", "readme-example-crowd"])
def test_readme_example_runs(marker):
    text = README.read_text()
    block = re.search(rf"<!-- {marker} -->\s*```python\n(.*?)```", text, re.S).group(1)
    exec(compile(block, "README example", "exec"), {"__name__": "readme_example"})


def test_ci_runs_the_readme_test_command():
    text = README.read_text()
    command = re.search(r"Run the tests:\s*```bash\n(.*?)\n```", text, re.S).group(1)
    ci = (README.parent / ".ci" / "run").read_text()
    assert command in ci.splitlines()
