"""Checkpoints of a followed run: the filter's state after a position, to resume a run cut off."""
from __future__ import annotations

import pickle

from kfcal.models.errors import KfcalError
from kfcal.sequences.writer import atomic_open

CHECKPOINT_VERSION = 1


def save_checkpoint(path: str, state: dict) -> None:
    """Atomically (an interrupted write leaves the previous checkpoint)."""
    with atomic_open(path, "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)


def load_checkpoint(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            st = pickle.load(f)
    except FileNotFoundError:
        raise KfcalError("no such checkpoint", path=path) from None
    except Exception as e:  # a checkpoint of another version or a damaged file
        raise KfcalError(f"not a kfcal checkpoint ({type(e).__name__})", path=path) from None
    if not isinstance(st, dict) or st.get("version") != CHECKPOINT_VERSION:
        raise KfcalError("not a kfcal checkpoint of this version", path=path)
    return st
