"""Network checkpoints: safetensors tensors with the JSON metadata in the file's own header.

One file holds the weights, the standardisation buffers and (for a training state) the
optimiser's tensors; the metadata (architecture, optics and its hash, input normalisation,
modal basis, training ranges, stages run, samples seen, metrics, versions) is the JSON string
under the header key ``benchctl``. Loading reads tensors and JSON only: nothing is unpickled,
so a checkpoint from anywhere cannot run code. A damaged, truncated or foreign file, or one
made for other optics, is refused with one line saying what is wrong.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

FORMAT = "benchctl-network/1"
HEADER_KEY = "benchctl"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


def save_checkpoint(path: Path, tensors: dict, metadata: dict, overwrite: bool = True) -> Path:
    """Write ``tensors`` (name → torch tensor) and ``metadata`` (JSON-able) atomically: a unique
    temporary name beside ``path``, then a rename, so a reader never sees half a file."""
    from safetensors.torch import save_file

    path = Path(path)
    if path.exists() and not overwrite:
        raise CheckpointError(f"{path}: exists; choose another name or pass --force")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    header = {HEADER_KEY: json.dumps({"format": FORMAT, **metadata}, allow_nan=False)}
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=header)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_metadata(path: Path) -> dict:
    """The metadata of a checkpoint, without reading its tensors."""
    from safetensors import safe_open

    path = _existing(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own types for every malformed header
        raise CheckpointError(
            f"{path}: not a readable safetensors checkpoint ({_short(exc)}); "
            "the file is damaged or not a benchctl model: retrain or copy it again"
        ) from None
    return _parse_header(path, header)


def load_checkpoint(path: Path, device="cpu") -> tuple[dict, dict]:
    """(tensors, metadata) of a checkpoint; every tensor is read, so truncation is found here."""
    from safetensors import safe_open

    path = _existing(path)
    try:
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    except Exception as exc:
        raise CheckpointError(f"{path}: damaged checkpoint ({_short(exc)}); retrain or copy it again") from None
    return tensors, _parse_header(path, header)


def check_optics(path: Path, metadata: dict, optics_hash: str, describe: str) -> None:
    """Refuse a checkpoint trained for other optics than the bench's (``describe`` names the bench's)."""
    trained = metadata.get("optics", {})
    if metadata.get("optics_hash") != optics_hash:
        theirs = ", ".join(f"{k} {v}" for k, v in trained.items() if k in ("preset", "modulation_lambda_over_d"))
        raise CheckpointError(
            f"{path}: trained for other optics ({theirs}; hash {metadata.get('optics_hash')}) than "
            f"this bench ({describe}; hash {optics_hash}); train one for it with 'benchctl train'"
        )


def _existing(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file; give an existing .safetensors file")
    return path


def _parse_header(path: Path, header: dict) -> dict:
    if HEADER_KEY not in header:
        raise CheckpointError(f"{path}: a safetensors file without benchctl metadata; it is not a benchctl model")
    try:
        metadata = json.loads(header[HEADER_KEY])
    except json.JSONDecodeError as exc:
        raise CheckpointError(
            f"{path}: damaged metadata ({exc.msg} at character {exc.pos}); retrain or copy it again"
        ) from None
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        found = metadata.get("format") if isinstance(metadata, dict) else type(metadata).__name__
        raise CheckpointError(f"{path}: checkpoint format {found!r}, expected {FORMAT!r}")
    return metadata


def _short(exc: Exception) -> str:
    return str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
