"""The API reference's two helpers: an MkDocs hook and a griffe extension (mkdocs.yml names this file
for both; nothing here is part of kfcal).

- The sources under the names they install as: the repository keeps kfcal's layers in top-level
  folders (models/, sequences/, viz/) that install as kfcal.models, kfcal.sequences and kfcal.viz
  (pyproject.toml's package-dir), and griffe (which reads the sources for mkdocstrings, statically)
  finds a package by its folder.  So before each build ``on_startup`` lays out
  build/api-sources/kfcal/ as links to kfcal/'s files with those three folders linked in.
- The docstrings cross-reference in Sphinx's roles (":func:`drift_check`",
  ":class:`~kfcal.result.CalibrationResult`"), which Markdown would print as they are: the extension
  shows each as its name in code, on every object as the sources are read.
"""
import re
import shutil
from pathlib import Path

from griffe import Extension

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("models", "sequences", "viz")  # pyproject.toml's [tool.setuptools.package-dir]
_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|obj|exc):`(~?)([^`<]*?)\s*(?:<[^>]*>)?`")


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


def _role_as_code(m: re.Match) -> str:
    name = m.group(2)
    return f"`{name.rsplit('.', 1)[-1] if m.group(1) else name}`"  # ~a.b.c shows c, as Sphinx does


class SphinxRolesAsCode(Extension):
    def on_instance(self, *, obj, **kwargs):
        if obj.docstring is not None:
            obj.docstring.value = _ROLE.sub(_role_as_code, obj.docstring.value)
