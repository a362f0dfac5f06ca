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



LAYERS = ("models", "sequences", "kfcal", "viz")  # each may import only the ones before it
# the edges up, each lazy (inside a function, checked), so that `import kfcal` never loads viz: the CLI,
# the application's entry, attaches the optional viewer (--rerun, `kfcal view`); the certificate
# (`kfcal.report`), whose content kfcal computes, is drawn by kfcal.viz.certificate (matplotlib) inside
# the call: the library's one entry that renders
ALLOWED_UP = {("kfcal.cli", "viz"), ("kfcal.certificate", "viz")}


def _modules() -> dict:
    """Every module of the four folders by its installed name: {name: path}."""
    out = {}
    for top in LAYERS:
        for f in sorted((REPO / top).rglob("*.py")):
            rel = f.relative_to(REPO / top).with_suffix("").parts
            out[".".join((("kfcal",) if top == "kfcal" else ("kfcal", top)) + rel).removesuffix(".__init__")] = f
    return out


def _imports(path: Path, module: str):
    """(imported name, line, at module level?) for every import statement of a file, lazy ones
    included, relative ones resolved; ``from a import b`` gives a.b (a module or a name in a)."""
    import ast

    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            yield n, node.lineno, id(node) in top_level


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "kfcal":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else "kfcal"


def test_layers_import_only_downward_and_by_the_kfcal_name():
    """models <- sequences <- kfcal <- viz, read from every module's import statements (lazy ones
    too): no edge up but the CLI's viewer and the certificate's renderer, those inside functions, and
    no import of the repository's folders by their bare names (installed, they exist only under kfcal)."""
    up, bare = [], []
    for mod, f in _modules().items():
        for name, line, top_level in _imports(f, mod):
            where = f"{f.relative_to(REPO)}:{line}"
            if name.split(".")[0] in ("models", "sequences", "viz"):
                bare.append(f"{where} imports {name}")
            to = _layer(name)
            if to is not None and LAYERS.index(to) > LAYERS.index(_layer(mod)) and (
                    (mod, to) not in ALLOWED_UP or top_level):
                up.append(f"{where} ({_layer(mod)}) imports {name} ({to})")
    assert not up, up
    assert not bare, bare


def _import_graph(module_level_only: bool, packages_run: bool = False) -> dict:
    """{module: {module it imports}} between kfcal's modules, from every import statement (or only the
    module-level ones); a package importing its own modules, and a module its own package, aside.
    ``packages_run``: importing P.m runs P's ``__init__`` first, so an importer outside P imports P too,
    and P its own modules."""
    mods = _modules()
    packages = {m for m, f in mods.items() if f.name == "__init__.py"}
    edges: dict = {m: set() for m in mods}
    for mod, f in mods.items():
        for name, _, top_level in _imports(f, mod):
            while name not in mods and "." in name:  # a name imported from a module: that module
                name = name.rsplit(".", 1)[0]
            if (module_level_only and not top_level) or name not in mods or mod.startswith(name + "."):
                continue
            if not name.startswith(mod + ".") or (packages_run and name != mod):
                edges[mod].add(name)
            if packages_run:
                parts = name.split(".")
                edges[mod] |= {p for p in (".".join(parts[:k]) for k in range(1, len(parts)))
                               if p in packages and not mod.startswith(p + ".") and p != mod}
    return edges


def _cycles(edges: dict) -> list:
    state: dict = {}
    cycles: list = []

    def visit(m, path):
        state[m] = "open"
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                cycles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])
    return cycles


def test_no_import_cycle_at_module_level():
    """The module-level imports between kfcal's modules form no cycle (a package importing its own
    modules, and a module its own package, aside)."""
    cycles = _cycles(_import_graph(module_level_only=True))
    assert not cycles, cycles


def test_no_import_cycle_counting_imports_inside_functions():
    """Nor do all of them, those inside functions included (and a package's ``__init__``, which
    importing one of its modules runs): an import put off to a function (for a measured start-up cost,
    an optional heavy part) must not hide a circle between two modules, each needing the other (the
    module they both need is missing)."""
    edges = _import_graph(module_level_only=False, packages_run=True)
    cycles = _cycles(edges)
    assert not cycles, cycles
