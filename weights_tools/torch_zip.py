"""Read `torch.save` files (the zip format, docs/authors-model.md §2) into NumPy arrays, without torch.

A torch checkpoint is a zip: `<top>/data.pkl` (a pickle), `<top>/data/<key>` (raw tensor storages),
`<top>/byteorder`. The pickle is a program for a stack machine and would run any callable it
names, so it goes through an unpickler that knows only the few globals a state dict or the
authors' `Normalizer` needs, each replaced by our own harmless stand-in. Any other global
refuses the whole file before anything it names is called.

Every size in the file is checked before memory is taken for it (see also s2m_embedded/bounded.py):
the checkpoint is a regular file of at most `MAX_CHECKPOINT_BYTES` (2 GiB), `data.pkl` at most
`MAX_PICKLE_BYTES` (1 MiB; the authors' largest is 11 KB) with memo indices no larger than a
pickler writes; storages and tensors together at most `MAX_STORAGE_BYTES` (2 GiB) and at most
`MAX_INFLATION` (16) times the file's size; a storage is read only up to what its `numel` says and
refused if its member is shorter; a tensor has at most 8 dimensions and never more elements than
its storage holds past its offset (whatever its strides).
"""
from __future__ import annotations

import _compat_pickle
import collections
import io
import math
import os
import pickle
import pickletools
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Tuple

import numpy as np

from s2m_embedded import bounded

from .errors import WeightsError

MAX_CHECKPOINT_BYTES = 2 << 30
MAX_PICKLE_BYTES = 1 << 20
MAX_STORAGE_BYTES = 2 << 30
MAX_INFLATION = bounded.MAX_INFLATION
MAX_TENSOR_DIMS = 8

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


def _rebuild_tensor(storage: Any, offset: Any, size: Any, stride: Any) -> np.ndarray:
    """Stand-in for torch._utils._rebuild_tensor_v2: a strided view of the storage, copied.

    A parameter never holds more elements than its storage has past its offset, so a tensor that
    claims more (a stride of 0 over a tiny storage, say) is refused before the copy is made."""
    if not isinstance(storage, _Storage):
        raise WeightsError("tensor refers to something that is not a storage")
    if not (_is_int(offset) and isinstance(size, tuple) and isinstance(stride, tuple)):
        raise WeightsError("tensor with malformed offset/size/stride")
    if (len(size) != len(stride) or len(size) > MAX_TENSOR_DIMS
            or any(not _is_int(v) or v < 0 for v in size + stride)):
        raise WeightsError(f"tensor with malformed size {str(size)[:60]} / stride {str(stride)[:60]}")
    base = storage.array
    numel = math.prod(size)
    if offset < 0 or offset > base.size:
        raise WeightsError(f"tensor at offset {offset} outside its storage ({base.size} elements)")
    if numel == 0:
        return np.zeros(size, base.dtype)
    if numel > base.size - offset or any(s > base.size for s in stride):
        raise WeightsError(f"tensor of size {list(size)} (stride {list(stride)}) claims more elements than its "
                           f"storage holds ({base.size})")
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= base.size:
        raise WeightsError(f"tensor of size {list(size)} at offset {offset} runs past its storage "
                           f"({base.size} elements)")
    item = base.itemsize
    view = np.lib.stride_tricks.as_strided(
        base[offset:], shape=size, strides=tuple(s * item for s in stride), writeable=False
    )
    return np.ascontiguousarray(view)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_pickle(data: bytes) -> None:
    """Walk the pickle's opcodes (without running them) and refuse memo indices no pickler writes:
    the C unpickler grows its memo to the largest index it meets, so `LONG_BINPUT 2**28` in a
    255-byte file would take gigabytes. A real pickler numbers memo entries 0, 1, 2, ..."""
    n_ops = 0
    for op, arg, _pos in pickletools.genops(data):
        n_ops += 1
        if op.name in _MEMO_OPS and (not _is_int(arg) or not 0 <= arg <= n_ops):
            raise WeightsError(f"pickle memo index {arg!r:.30} where a pickler writes at most {n_ops}")


_MEMO_OPS = frozenset({"PUT", "BINPUT", "LONG_BINPUT", "GET", "BINGET", "LONG_BINGET"})


# (module, name) -> what the restricted unpickler hands back instead of the real object.
_ALLOWED: Dict[Tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): None,  # the unpickler's own _rebuild (it counts bytes)
    ("__main__", "Normalizer"): Normalizer,
    **{("torch", name): _StorageType(name) for name in STORAGE_DTYPES},
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, zf: zipfile.ZipFile, top: str, byteorder: str, where: str, budget: int) -> None:
        super().__init__(file)
        self._zf, self._top, self._order, self._where = zf, top, byteorder, where
        self._storages: Dict[str, _Storage] = {}
        self._budget = budget  # bytes of storages and tensors this file may still make

    def find_class(self, module: str, name: str) -> Any:
        # protocol-2 pickles spell Python 3 names the Python 2 way (__builtin__.eval): report the real one
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        try:
            found = _ALLOWED[(module, name)]
            return self._rebuild if found is None else found
        except KeyError:
            raise WeightsError(
                f"{self._where}: refused: its pickle asks for the global '{module}.{name}', which a checkpoint "
                "never needs (only tensors, OrderedDict and Normalizer are allowed); nothing from it was run"
            ) from None

    def _spend(self, nbytes: int, what: str) -> None:
        if nbytes > self._budget:
            raise WeightsError(f"{self._where}: {what} would take more bytes than this file can hold "
                               f"({self._budget} left of at most {MAX_INFLATION} x its size)")
        self._budget -= nbytes

    def _rebuild(self, storage: Any, offset: Any, size: Any, stride: Any, *_rest: Any) -> np.ndarray:
        if isinstance(size, tuple) and len(size) <= MAX_TENSOR_DIMS and all(_is_int(n) and n >= 0 for n in size):
            if isinstance(storage, _Storage) and math.prod(size) <= storage.array.size:
                self._spend(math.prod(size) * storage.array.itemsize, f"tensor of size {list(size)}")
        return _rebuild_tensor(storage, offset, size, stride)

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise WeightsError(f"{self._where}: unknown persistent reference {_short(pid)}")
        _, stype, key, _location, numel = pid
        if not isinstance(stype, _StorageType) or not isinstance(key, str) or not _is_int(numel) or numel < 0:
            raise WeightsError(f"{self._where}: malformed storage reference {_short(pid)}")
        if key not in self._storages:
            dtype = np.dtype(("<" if self._order == "little" else ">") + STORAGE_DTYPES[stype.name])
            entry = f"{self._top}/data/{key}"
            try:
                info = self._zf.getinfo(entry)
            except KeyError:
                raise WeightsError(f"{self._where}: storage '{entry[:80]}' is missing from the zip") from None
            nbytes = numel * dtype.itemsize
            if info.file_size != nbytes:  # torch writes each storage's bytes exactly
                raise WeightsError(f"{self._where}: storage '{key[:40]}' holds {info.file_size} bytes, "
                                   f"{numel} x {dtype.itemsize} expected")
            self._spend(nbytes, f"storage '{key[:40]}' ({numel} elements)")
            with self._zf.open(info) as member:
                raw = member.read(nbytes)  # never more than numel says, whatever the member claims
            if len(raw) < nbytes:
                raise WeightsError(f"{self._where}: storage '{key[:40]}' is cut short ({len(raw)} of {nbytes} bytes)")
            arr = np.frombuffer(raw, dtype=dtype, count=numel)
            self._storages[key] = _Storage(arr.astype(dtype.newbyteorder("=")))
        return self._storages[key]


def _short(obj: Any) -> str:
    """A bounded repr (a crafted object may nest too deeply for repr)."""
    try:
        return repr(obj)[:80]
    except RecursionError:
        return f"<deeply nested {type(obj).__name__}>"


def load(path: str | Path) -> Any:
    """Unpickle a torch zip checkpoint into OrderedDicts of NumPy arrays (or a `Normalizer`);
    anything else at the top (a list, a tuple) is refused."""
    path = Path(path)
    where = str(path)
    try:
        f = bounded.open_regular(path, MAX_CHECKPOINT_BYTES, "PyTorch checkpoint", WeightsError)
    except OSError as e:
        raise WeightsError(f"{where}: cannot read: {e.strerror}") from None
    with f:
        try:
            return _load(f, where)
        except WeightsError as e:
            if str(e).startswith(where):
                raise
            raise WeightsError(f"{where}: {e}") from None
        except (pickle.UnpicklingError, TypeError, AttributeError, IndexError, KeyError, RecursionError) as e:
            raise WeightsError(f"{where}: corrupt pickle in checkpoint ({type(e).__name__}: {str(e)[:100]})") from None
        except bounded.ZIP_ERRORS as e:
            raise WeightsError(
                f"{where}: truncated or corrupt checkpoint ({type(e).__name__}: {str(e)[:100]}); copy the file again"
            ) from None


def _load(f: Any, where: str) -> Any:
    head = f.read(4)
    f.seek(0)
    if not head.startswith(b"PK"):
        if head[:1] == b"\x80":
            raise WeightsError(
                f"{where}: unsupported: legacy (pre-zip) torch serialization; re-save it with a current torch "
                "(torch.save(torch.load(f), f))"
            )
        raise WeightsError(f"{where}: not a PyTorch checkpoint (no zip signature)")
    size = os.fstat(f.fileno()).st_size
    with zipfile.ZipFile(f) as zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        if len(set(names)) != len(names):
            raise WeightsError(f"{where}: a zip entry name appears twice; the file is damaged or crafted")
        pkls = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkls) != 1:
            raise WeightsError(f"{where}: not a torch zip checkpoint (expected one <top>/data.pkl entry)")
        top = pkls[0].split("/")[0]
        order = "little"  # torch before 1.13 wrote no byteorder record and was little-endian only
        if f"{top}/byteorder" in names:
            with zf.open(f"{top}/byteorder") as m:
                record = m.read(16)
            order = record.decode("ascii", "replace").strip()
            if order not in ("little", "big"):
                raise WeightsError(f"{where}: unknown byteorder record {record[:16]!r}")
        info = zf.getinfo(pkls[0])
        if info.file_size > MAX_PICKLE_BYTES:
            raise WeightsError(f"{where}: data.pkl of {info.file_size} bytes, more than any checkpoint "
                               f"({MAX_PICKLE_BYTES} at most)")
        with zf.open(info) as m:
            data = m.read(MAX_PICKLE_BYTES + 1)
        if len(data) > MAX_PICKLE_BYTES:
            raise WeightsError(f"{where}: data.pkl longer than its zip entry says")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # the STRING opcode's escapes, when crafted
                _check_pickle(data)
        except ValueError as e:  # an unknown opcode, or an argument that runs past the end
            raise WeightsError(f"{where}: corrupt pickle in checkpoint ({str(e)[:100]})") from None
        budget = min(MAX_STORAGE_BYTES, max(MAX_INFLATION * size, 1 << 20))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            obj = _RestrictedUnpickler(io.BytesIO(data), zf, top, order, where, budget).load()
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise WeightsError(f"{where}: a state dict whose keys are not all names")
    elif not isinstance(obj, Normalizer):
        raise WeightsError(f"{where}: holds a {type(obj).__name__}, not a state dict or a Normalizer")
    return obj
