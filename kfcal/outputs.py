"""What a command writes, checked before it works: no output is one of its inputs (or another output),
and every output can be written where it is to go.

Every command that writes calls :func:`check_outputs` first, with what it reads and what it writes,
each as ``(role, path)``: the role is how the user named it (``"-o"``, ``"--prior"``, ``"log"`` for a
positional argument), so that the one-line refusal (a :class:`KfcalError`, exit 2) names both files as
the user gave them (``-o unit.csv is the log unit.csv (the same file): ...``).  A new command does the
same, e.g. a report of a result against previous ones::

    check_outputs([("result", a.result), *(("--previous", p) for p in a.previous)], [("-o", a.output)])
"""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from kfcal.models.errors import KfcalError


def _identity(path: str):
    """A file's identity: its device and inode where it exists (a symbolic or hard link is the same file),
    else its absolute path with the links of its folders resolved."""
    try:
        st = os.stat(path)
        return st.st_dev, st.st_ino
    except OSError:
        return os.path.realpath(path)


def _given(pairs) -> list:
    return [(role, str(p)) for role, p in pairs if p is not None and str(p) != "-"]


def check_outputs(inputs, outputs, folders=(), supersedes=()) -> None:
    """Refuse, before any work, what would lose a file the user has or end the run without its output.

    ``inputs``: ``[(role, path)]``, the files the command reads (None and ``-``, standard input, are
    skipped; a path that does not exist is left to the command's own error); ``outputs``: ``[(role,
    path)]``, the files it writes (None skipped); ``folders``: ``[(role, path)]``, folders it writes
    into and creates (with their parents) when missing, as ``simulate``'s OUT_DIR; an output inside one
    of them is checked against it.  ``supersedes``: ``{(output role, input role)}``, an output allowed to
    replace that input because it carries it forward (``--checkpoint`` written over the ``--resume`` it
    continues).

    Refused (:class:`KfcalError`, one line naming both): an output that is an input or another output
    (the same path, a symbolic link to it or a hard link: the same device and inode); an output that
    is a folder, in a folder that does not exist or is not a folder, in one the user cannot write in,
    or a read-only file (as a plain ``open`` would refuse it).  A folder the user cannot write in is
    told by its permissions and then by creating (and removing at once) a probe file there, since root
    passes every permission check but still cannot write on a read-only mount, in /proc or /sys.  An
    output that exists and is not a regular file (/dev/null, a pipe) is written into, not replaced, and
    is compared with nothing.
    """
    ins, outs = _given(inputs), _given(outputs)
    made = {os.path.realpath(p): (role, p) for role, p in _given(folders)}
    for role, d in made.values():
        _check_folder(role, d)
    seen: list = []  # (identity, role, path) of the outputs so far
    for role, p in outs:
        try:
            st = os.stat(p)
        except OSError:
            st = None
        if st is not None and stat.S_ISDIR(st.st_mode):
            raise KfcalError(f"{role} {p} is a folder: give a file name (e.g. {Path(p) / 'result.json'})")
        if st is not None and not stat.S_ISREG(st.st_mode):
            continue  # a device or a pipe: written into, as a plain open would
        if st is not None and not os.access(p, os.W_OK):
            raise KfcalError(f"{role} {p}: permission denied (the file is read-only or another user's: kfcal "
                             "does not replace it)")
        parent = os.path.dirname(p) or "."
        if os.path.realpath(parent) not in made:
            _check_parent(role, p, parent)
        me = _identity(p)
        for i_role, i in ins:
            if os.path.exists(i) and _identity(i) == me and (role, i_role) not in supersedes:
                raise KfcalError(f"{role} {p} is the {i_role} {i} (the same file): an output never overwrites an "
                                 f"input; give {role} another file")
        for ident, o_role, o in seen:
            if ident == me:
                raise KfcalError(f"{role} {p} is the {o_role} {o} (the same file): give them different files")
        seen.append((me, role, p))


def _check_parent(role: str, p: str, parent: str) -> None:
    """The folder an output file goes in: there, a folder, one the user can write in."""
    try:
        os.stat(parent)
    except PermissionError:  # a folder on the way the user may not look in: it may well exist
        raise KfcalError(f"{role} {p}: cannot write in {parent} (permission denied)") from None
    except OSError:
        pass
    up = _existing(parent)
    if not os.path.isdir(up):
        raise KfcalError(f"{role} {p}: {up} is a file, not a folder")
    if up != parent:
        raise KfcalError(f"{role} {p}: its folder {parent} does not exist (kfcal creates no folder for a file: "
                         "make it first)")
    _writable(role, p, parent)


def _check_folder(role: str, d: str) -> None:
    """A folder the command creates (with its parents) if missing, and writes in."""
    up = _existing(d)
    if not os.path.isdir(up):
        raise KfcalError(f"{role} {d} is a file, not a folder" if up == d else f"{role} {d}: {up} is a file, "
                         "not a folder")
    _writable(role, d, up)


def _existing(path: str) -> str:
    """``path`` or the nearest of its folders that exists (``file.txt`` of ``file.txt/a/b``)."""
    while not os.path.exists(path):
        up = os.path.dirname(path) or "."
        if up == path:
            break
        path = up
    return path


def _writable(role: str, p: str, folder: str) -> None:
    why = None
    if not os.access(folder, os.W_OK | os.X_OK):
        why = "permission denied"
    else:
        try:  # root passes os.access everywhere: create a file there (a read-only mount, /proc, /sys)
            fd, probe = tempfile.mkstemp(prefix=".kfcal-probe-", dir=folder)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            why = e.strerror
    if why:
        raise KfcalError(f"{role} {p}: cannot write in {folder} ({why})")
