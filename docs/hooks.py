"""MkDocs hook: the API reference's sources under the names they install as.

The repository keeps kfcal's layers in top-level folders (models/, sequences/, viz/) that install as
kfcal.models, kfcal.sequences and kfcal.viz (pyproject.toml's package-dir).  The API reference reads
the sources statically (griffe, through mkdocstrings), which finds a package by its folder; so before
the build this lays out build/api-sources/kfcal/ as links to kfcal/'s files with those three folders
linked in as subpackages.  Nothing is imported and nothing in the repository is changed.
"""
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("models", "sequences", "viz")  # pyproject.toml's [tool.setuptools.package-dir]


def on_startup(command, dirty):
    # on_startup: before mkdocstrings reads its handler's paths (on_config is too late for them)
    tree = ROOT / "build" / "api-sources" / "kfcal"
    shutil.rmtree(tree.parent, ignore_errors=True)
    tree.mkdir(parents=True)
    for p in (ROOT / "kfcal").iterdir():
        if p.name != "__pycache__":
            (tree / p.name).symlink_to(p)
    for layer in LAYERS:
        (tree / layer).symlink_to(ROOT / layer)


# The docstrings cross-reference in Sphinx's roles (":func:`drift_check`", ":class:`~kfcal.result.CalibrationResult`"),
# which Markdown would print as they are: the API reference shows each as its name in code.  A griffe
# extension (mkdocs.yml, the python handler's `extensions`), on every object as the sources are read.
import re  # noqa: E402  (the extension's own imports, beside it)

from griffe import Extension  # noqa: E402

_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|obj|exc):`(~?)([^`<]*?)\s*(?:<[^>]*>)?`")


def _role_as_code(m: re.Match) -> str:
    name = m.group(2)
    return f"`{name.rsplit('.', 1)[-1] if m.group(1) else name}`"


class SphinxRolesAsCode(Extension):
    def on_instance(self, *, obj, **kwargs):
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(_role_as_code, obj.docstring.value)
