import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")


def test_ruff_is_clean():
    ruff = Path(sys.executable).with_name("ruff")  # installed with the test extra beside this Python
    res = subprocess.run([str(ruff), "check", "."], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_code_and_readme_carry_no_dates():
    """Measurement history lives in docs/log.md; code and the README say what is, not when."""
    files = [ROOT / "README.md", *sorted(p for d in ("foldrl", "envs", "recipes", "benchmarks", "tests", "scripts")
                                         for p in (ROOT / d).rglob("*.py"))]
    dated = [f"{p.relative_to(ROOT)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
             if DATE.search(line) and p.name != "test_tooling.py"]
    assert not dated, dated
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200
