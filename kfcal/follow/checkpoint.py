"""Checkpoints of a followed run: its state after a position, as data, to resume a run cut off.

A checkpoint is a JSON file (numbers, strings and lists only: loading it runs no code), versioned,
holding the identity of what it belongs to: the log (its path, the bytes and lines consumed and the
SHA-256 of those bytes), the sequence (the SHA-256 of its canonical text), the model and the kfcal
version.  Resuming against anything else is refused with an error naming what differs.
"""
from __future__ import annotations

import hashlib
import json

from kfcal import __version__
from kfcal.models.errors import KfcalError
from kfcal.sequences.writer import atomic_open

FORMAT = "kfcal-checkpoint"
CHECKPOINT_VERSION = 2  # 1 was a pickle (never loaded again: it could run code)


def sequence_digest(seq) -> str:
    """The SHA-256 of a sequence's canonical text (site, positions, noise): what a checkpoint is of."""
    text = seq.to_toml() + repr(list(map(tuple, seq.positions))) + repr(sorted(seq.early_stop.items()))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def save_checkpoint(path: str, log_id: dict, seq, state: dict, prior_sha256: str | None = None) -> None:
    """Write ``state`` (plain data) with the identity of the log (``log_id``), the sequence and the
    fixture prior (its file's SHA-256, or None) atomically (an interrupted write leaves the previous)."""
    doc = {"format": FORMAT, "version": CHECKPOINT_VERSION, "kfcal_version": __version__, "log": log_id,
           "sequence_sha256": sequence_digest(seq), "prior_sha256": prior_sha256, "state": state}
    text = json.dumps(doc, allow_nan=False)
    with atomic_open(path) as f:
        f.write(text)


def load_checkpoint(path: str, seq, prior_sha256: str | None = None) -> dict:
    """The checkpoint's document, checked: its format, version, kfcal version, sequence and prior (the
    log is checked by the caller once it has read the log's first bytes again)."""
    try:
        with open(path, "rb") as f:
            doc = json.loads(f.read().decode("utf-8"))
    except FileNotFoundError:
        raise KfcalError("no such checkpoint", path=path) from None
    except (OSError, UnicodeDecodeError, ValueError):  # a pickle of version 1, a damaged or foreign file
        raise KfcalError("not a kfcal checkpoint (not JSON: an old or damaged file)", path=path) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise KfcalError("not a kfcal checkpoint", path=path)
    if doc.get("version") != CHECKPOINT_VERSION:
        raise KfcalError(f"checkpoint version {doc.get('version')!r}, this kfcal reads {CHECKPOINT_VERSION}", path=path)
    if doc.get("kfcal_version") != __version__:
        raise KfcalError(f"a checkpoint of kfcal {doc.get('kfcal_version')}, this is {__version__}: calibrate "
                         "again from the start", path=path)
    if doc.get("sequence_sha256") != sequence_digest(seq):
        raise KfcalError("a checkpoint of another sequence file (its site, positions or noise differ)", path=path)
    if doc.get("prior_sha256") != prior_sha256:
        raise KfcalError("a checkpoint of a run with another --prior (or with none): give the same", path=path)
    return doc


def check_log(doc: dict, path: str, log_id: dict, ckpt_path: str) -> None:
    """Refuse a log that is not the one the checkpoint was written from."""
    want = doc["log"]
    if want["sha256"] != log_id["sha256"] or want["consumed"] != log_id["consumed"] \
            or want["lines"] != log_id["lines"]:
        raise KfcalError(f"the checkpoint is of another log (its first {want['consumed']} bytes differ from "
                         f"{path}'s, or it changed since)", path=ckpt_path)
