"""The install: `kfcal` is the only top-level name it adds, so a user's own `models/` folder is safe."""
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_one_top_level_package(tmp_path):
    """Build the wheel as pip would and look inside: kfcal/ and its dist-info, nothing else."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path), str(REPO)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("kfcal-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"kfcal"}, sorted(tops)
    # every source file of the repository's layers is inside, under its kfcal name
    mapped = {"kfcal": "kfcal", "models": "kfcal/models", "sequences": "kfcal/sequences", "viz": "kfcal/viz"}
    want = {f"{mapped[f.relative_to(REPO).parts[0]]}/{'/'.join(f.relative_to(REPO).parts[1:])}"
            for top in mapped for f in (REPO / top).rglob("*") if f.suffix in (".py", ".js")
            and "__pycache__" not in f.parts}
    assert want - set(names) == set(), sorted(want - set(names))


def test_a_project_with_its_own_models_folder_imports_kfcal(tmp_path):
    """A notebook in a project that has models/, sequences/ and viz/ of its own (each fails on import)."""
    for name in ("models", "sequences", "viz"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(f"raise ImportError('the user\\'s own {name}')\n")
    code = ("import kfcal.api, kfcal.cli, kfcal.follow\n"
            "from kfcal.models import params\n"
            "assert params.__file__.startswith(" + repr(str(REPO)) + ") or 'site-packages' in params.__file__\n"
            "import models\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    # kfcal and its layers import; the user's `models` is the user's (its own ImportError)
    assert "the user's own models" in p.stderr and "kfcal" not in p.stderr.split("Traceback")[0], p.stderr
    assert p.stderr.count("File ") <= 2, p.stderr  # the failure is the last line of code, not inside kfcal
    cli = subprocess.run([sys.executable, "-m", "kfcal", "--help"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert cli.returncode == 0 and "calibrate" in cli.stdout, cli.stderr
