"""Read `torch.save` files (the zip format, REFERENCE §2) into NumPy arrays, without torch.

A torch checkpoint is a zip: `<top>/data.pkl` (a pickle), `<top>/data/<key>` (raw tensor storages),
`<top>/byteorder`. The pickle is a program for a stack machine and would run any callable it
names, so it goes through an unpickler that knows only the few globals a state dict or the
authors' `Normalizer` needs, each replaced by our own harmless stand-in. Any other global
refuses the whole file before anything it names is called.
"""
from __future__ import annotations

import _compat_pickle
import collections
import io
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Tuple

import numpy as np

from .errors import WeightsError

# torch storage class name -> NumPy element type (byte order applied per file).
STORAGE_DTYPES: Dict[str, str] = {
    "FloatStorage": "f4",
    "DoubleStorage": "f8",
    "HalfStorage": "f2",
    "LongStorage": "i8",
    "IntStorage": "i4",
    "ShortStorage": "i2",
    "CharStorage": "i1",
    "ByteStorage": "u1",
    "BoolStorage": "?",
}


@dataclass
class Normalizer:
    """Plain stand-in for the authors' `__main__.Normalizer`: its attributes, nothing callable."""

    attributes: Dict[str, Any] = field(default_factory=dict)

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise WeightsError("normalizer pickle carries a non-dict state; not an authors' Normalizer")
        self.attributes = dict(state)


@dataclass(frozen=True)
class _StorageType:
    name: str


class _Storage:
    """A storage as the pickle references it; its bytes are read from the zip on first use."""

    def __init__(self, array: np.ndarray) -> None:
        self.array = array


def _rebuild_tensor(storage: Any, offset: Any, size: Any, stride: Any, *_rest: Any) -> np.ndarray:
    """Stand-in for torch._utils._rebuild_tensor_v2: a strided view of the storage, copied."""
    if not isinstance(storage, _Storage):
        raise WeightsError("tensor refers to something that is not a storage")
    if not (isinstance(offset, int) and isinstance(size, tuple) and isinstance(stride, tuple)):
        raise WeightsError("tensor with malformed offset/size/stride")
    if len(size) != len(stride) or any(not isinstance(v, int) or v < 0 for v in size + stride):
        raise WeightsError(f"tensor with malformed size {size} / stride {stride}")
    base = storage.array
    numel = int(np.prod(size)) if size else 1
    if numel == 0:
        return np.zeros(size, base.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if offset < 0 or last >= base.size:
        raise WeightsError(f"tensor of size {size} at offset {offset} runs past its storage ({base.size} elements)")
    item = base.itemsize
    view = np.lib.stride_tricks.as_strided(
        base[offset:], shape=size, strides=tuple(s * item for s in stride), writeable=False
    )
    return np.ascontiguousarray(view)


# (module, name) -> what the restricted unpickler hands back instead of the real object.
_ALLOWED: Dict[Tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("__main__", "Normalizer"): Normalizer,
    **{("torch", name): _StorageType(name) for name in STORAGE_DTYPES},
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, zf: zipfile.ZipFile, top: str, byteorder: str, where: str) -> None:
        super().__init__(file)
        self._zf, self._top, self._order, self._where = zf, top, byteorder, where
        self._storages: Dict[str, _Storage] = {}

    def find_class(self, module: str, name: str) -> Any:
        # protocol-2 pickles spell Python 3 names the Python 2 way (__builtin__.eval): report the real one
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise WeightsError(
                f"{self._where}: refused: its pickle asks for the global '{module}.{name}', which a checkpoint "
                "never needs (only tensors, OrderedDict and Normalizer are allowed); nothing from it was run"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise WeightsError(f"{self._where}: unknown persistent reference {pid!r:.80}")
        _, stype, key, _location, numel = pid
        if not isinstance(stype, _StorageType) or not isinstance(key, str) or not isinstance(numel, int):
            raise WeightsError(f"{self._where}: malformed storage reference {pid!r:.80}")
        if key not in self._storages:
            dtype = np.dtype(("<" if self._order == "little" else ">") + STORAGE_DTYPES[stype.name])
            entry = f"{self._top}/data/{key}"
            try:
                raw = self._zf.read(entry)
            except KeyError:
                raise WeightsError(f"{self._where}: storage '{entry}' is missing from the zip") from None
            if len(raw) < numel * dtype.itemsize:
                raise WeightsError(
                    f"{self._where}: storage '{key}' holds {len(raw)} bytes, {numel} x {dtype.itemsize} expected"
                )
            arr = np.frombuffer(raw, dtype=dtype, count=numel)
            self._storages[key] = _Storage(arr.astype(dtype.newbyteorder("=")))
        return self._storages[key]


def load(path: str | Path) -> Any:
    """Unpickle a torch zip checkpoint into OrderedDicts of NumPy arrays (or a `Normalizer`)."""
    path = Path(path)
    where = str(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise WeightsError(f"{where}: cannot read: {e.strerror}") from None
    if not head.startswith(b"PK"):
        if head[:1] == b"\x80":
            raise WeightsError(
                f"{where}: unsupported: legacy (pre-zip) torch serialization; re-save it with a current torch "
                "(torch.save(torch.load(f), f))"
            )
        raise WeightsError(f"{where}: not a PyTorch checkpoint (no zip signature)")
    try:
        with zipfile.ZipFile(path) as zf:
            pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
            if len(pkls) != 1:
                raise WeightsError(f"{where}: not a torch zip checkpoint (expected one <top>/data.pkl entry)")
            top = pkls[0].split("/")[0]
            try:
                order = zf.read(f"{top}/byteorder").decode("ascii").strip()
            except KeyError:
                order = "little"  # torch before 1.13 wrote no byteorder record and was little-endian only
            if order not in ("little", "big"):
                raise WeightsError(f"{where}: unknown byteorder record {order!r}")
            data = io.BytesIO(zf.read(pkls[0]))
            try:
                return _RestrictedUnpickler(data, zf, top, order, where).load()
            except WeightsError:
                raise
            except (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError, ValueError) as e:
                raise WeightsError(f"{where}: corrupt pickle in checkpoint ({type(e).__name__}: {e})") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as e:
        raise WeightsError(f"{where}: truncated or corrupt zip ({e}); copy the file again") from None
