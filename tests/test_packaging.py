"""srcloc installs like a Python package: a wheel that builds and imports on its own, the
`srcloc` script after the README's one `source …/activate` line, and `python -m srcloc`."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import srcloc

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=900, **kw)
    assert result.returncode == 0, f"{cmd}: {result.stderr[-3000:]}"
    return result


def test_wheel_builds_and_imports_on_its_own(tmp_path):
    # The build backend is maturin, as `pip install .` runs it; CARGO_TARGET_DIR (set by the
    # Makefile) lets it reuse the cargo cache of the development build.
    _run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(tmp_path)])
    (wheel,) = tmp_path.glob("srcloc-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("srcloc/_core.") and n.endswith(".so") for n in names), names
    sources = {"srcloc/__main__.py", "srcloc/cli/__main__.py", "srcloc/models/extractors.py"}
    assert sources <= set(names), names
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA")))
    assert b"Requires-Dist: torch" in metadata and b"Requires-Dist: numpy" in metadata

    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site),
          str(wheel)])  # fmt: skip
    # The installed wheel, not this checkout, must answer: its folder comes first on the path
    # and the check runs outside the clone.
    env = {**os.environ, "PYTHONPATH": str(site)}
    probe = (
        "import srcloc, srcloc._core, srcloc.pnp, numpy as np; "
        "print(srcloc.__file__); "
        "print(srcloc.pnp.ransac(np.zeros((4, 2)), np.ones((4, 3)), np.eye(3)).cam_from_world)"
    )
    out = _run([sys.executable, "-c", probe], env=env, cwd=tmp_path).stdout.splitlines()
    assert Path(out[0]).is_relative_to(site), out
    version = _run([sys.executable, "-m", "srcloc", "--version"], env=env, cwd=tmp_path)
    assert version.stdout.strip() == f"srcloc {srcloc.__version__}"


def test_readme_activate_line_puts_srcloc_on_the_path():
    # A new shell with the virtual environment nowhere on PATH, as a user's terminal has it.
    venv = Path(sys.prefix)
    assert (venv / "bin" / "activate").is_file(), f"{venv}: pytest must run inside the venv"
    path = os.pathsep.join(
        p for p in os.environ["PATH"].split(os.pathsep) if not Path(p).is_relative_to(venv)
    )
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = path
    script = f'source "{venv}/bin/activate" && srcloc --version && python -m srcloc --help'
    result = _run(["bash", "-c", script], env=env, cwd=REPO)
    assert result.stdout.startswith(f"srcloc {srcloc.__version__}\n")
    assert "usage: srcloc" in result.stdout
    readme = (REPO / "README.md").read_text()
    assert "source ~/.cache/srcloc/venv/bin/activate" in readme
