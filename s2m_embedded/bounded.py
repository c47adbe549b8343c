"""Reading files whose sizes cannot be trusted: every length is checked before anything is allocated.

A size read from a file (a JSON text, a zip member, a `.npy` header's shape) is compared with what
the file can hold and with a fixed limit before memory is taken for it, so a tiny crafted file
cannot make a reader allocate gigabytes. Only regular files are read: a FIFO, a device (a symlink
to /dev/zero) or a directory is refused at open, without blocking.

Limits (far above any Step2Motion model: the authors' bundle is 14.6 MB, its manifest 3 KB):
JSON texts `MAX_JSON_CHARS` (1 MiB) nested at most `MAX_JSON_DEPTH` (32) deep; `.npz` files at most
`MAX_NPZ_MEMBERS` (4096) members, `.npy` headers `MAX_NPY_HEADER` (16 KiB), at most `MAX_NPY_DIMS`
(8) dimensions; the arrays' total bytes at most the caller's limit and at most
`MAX_INFLATION` (16) times the file's size (a deflated member cannot claim more than that).
"""
from __future__ import annotations

import ast
import lzma
import math
import os
import re
import stat
import struct
import zipfile
import zlib
from pathlib import Path
from typing import BinaryIO, Dict, Type, Union

import numpy as np

from .errors import S2MError

MAX_JSON_CHARS = 1 << 20
MAX_JSON_DEPTH = 32
MAX_NPZ_MEMBERS = 4096
MAX_NPY_HEADER = 16 << 10
MAX_NPY_DIMS = 8
MAX_INFLATION = 16

# What a zip reader raises on damaged, odd or hostile members (unsupported or encrypted
# compression, bad streams, sizes that overflow), besides BadZipFile.
ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OverflowError, struct.error, zlib.error,
              lzma.LZMAError, NotImplementedError, RuntimeError, ValueError, UnicodeDecodeError, OSError)

PathLike = Union[str, Path]


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(path: PathLike, max_bytes: int, what: str = "file",
                 error: Type[Exception] = S2MError) -> BinaryIO:
    """`path` opened for binary reading, refused (with `error`) unless it is a regular file of at
    most `max_bytes`. The open never blocks (O_NONBLOCK, so a FIFO with no writer cannot hang);
    a missing file raises FileNotFoundError as open() would."""
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except IsADirectoryError:
        raise error(f"{path}: is a directory, a {what} expected") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: {_kind(st.st_mode)}, not a regular file; give the {what} itself")
        if st.st_size > max_bytes:
            raise error(f"{path}: {st.st_size} bytes, more than any {what} ({max_bytes} bytes at most)")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: PathLike, max_bytes: int, what: str = "file", error: Type[Exception] = S2MError) -> bytes:
    """The whole of a regular file of at most `max_bytes` (see open_regular); the read is bounded
    too, so a file that grows while it is read cannot exceed the limit."""
    with open_regular(path, max_bytes, what, error) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise error(f"{path}: grew past {max_bytes} bytes while it was read")
    return data


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.S)


def json_loads(text: Union[str, bytes], where: str, error: Type[Exception] = S2MError,
               max_chars: int = MAX_JSON_CHARS, max_depth: int = MAX_JSON_DEPTH) -> object:
    """Parse JSON whose length and nesting are checked first (json would recurse once per level)."""
    import json

    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as e:
            raise error(f"{where}: not UTF-8 text (byte {e.start}); not valid JSON") from None
    if len(text) > max_chars:
        raise error(f"{where}: {len(text)} characters of JSON, more than {max_chars}")
    skeleton = np.frombuffer(_JSON_STRING.sub('""', text).encode("utf-8", "replace"), np.uint8)
    steps = (np.isin(skeleton, (ord("["), ord("{"))).astype(np.int32)
             - np.isin(skeleton, (ord("]"), ord("}"))).astype(np.int32))
    if steps.size and int(np.cumsum(steps).max()) > max_depth:
        raise error(f"{where}: JSON nested more than {max_depth} deep; not a file this program writes")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError; so are 5000-digit numbers
        raise error(f"{where}: not valid JSON ({str(e)[:120]})") from None


def _npy_header(f: BinaryIO, where: str, error: Type[Exception],
                kinds: str = "biuf") -> tuple[np.dtype, tuple, bool, int]:
    magic = f.read(8)
    if len(magic) != 8 or magic[:6] != b"\x93NUMPY" or magic[6] not in (1, 2, 3):
        raise error(f"{where}: not a .npy array (bad magic)")
    size_bytes = 2 if magic[6] == 1 else 4
    raw = f.read(size_bytes)
    if len(raw) != size_bytes:
        raise error(f"{where}: .npy header cut short")
    hlen = int.from_bytes(raw, "little")
    if hlen > MAX_NPY_HEADER:
        raise error(f"{where}: .npy header of {hlen} bytes, more than {MAX_NPY_HEADER}")
    text = f.read(hlen)
    if len(text) != hlen:
        raise error(f"{where}: .npy header cut short")
    try:
        header = ast.literal_eval(text.decode("utf-8" if magic[6] == 3 else "latin1"))
    except (SyntaxError, ValueError, TypeError, RecursionError, MemoryError, UnicodeDecodeError):
        raise error(f"{where}: unreadable .npy header") from None
    if not (isinstance(header, dict) and set(header) == {"descr", "fortran_order", "shape"}):
        raise error(f"{where}: .npy header is not {{descr, fortran_order, shape}}")
    descr, fortran, shape = header["descr"], header["fortran_order"], header["shape"]
    if not isinstance(descr, str) or not isinstance(fortran, bool) or not isinstance(shape, tuple):
        raise error(f"{where}: malformed .npy header")
    try:
        dtype = np.dtype(descr)
    except (TypeError, ValueError):
        raise error(f"{where}: .npy dtype {descr[:40]!r} unknown") from None
    if dtype.kind not in kinds or dtype.fields is not None or dtype.subdtype is not None or dtype.hasobject:
        raise error(f"{where}: .npy dtype {dtype} refused (only plain numbers{' and text' * ('U' in kinds)} "
                    "are read)")
    if len(shape) > MAX_NPY_DIMS or any(not isinstance(n, int) or isinstance(n, bool) or n < 0 for n in shape):
        raise error(f"{where}: .npy shape {str(shape)[:60]} malformed")
    return dtype, shape, fortran, 8 + size_bytes + hlen


def read_npz(path: PathLike, max_bytes: int, what: str = "file", error: Type[Exception] = S2MError,
             dtypes: str = "biuf") -> Dict[str, np.ndarray]:
    """Every array of an `.npz` (no pickles), each member's size checked against its header and the
    total against `max_bytes` and MAX_INFLATION x the file's size before it is read. `dtypes`:
    the dtype kinds accepted (numbers by default; add "U" for text arrays)."""
    where = str(path)
    with open_regular(path, max_bytes, what, error) as f:
        file_size = os.fstat(f.fileno()).st_size
        head = f.read(4)
        f.seek(0)
        if head[:2] != b"PK":
            kind = "a plain .npy array" if head == b"\x93NUM" else "not a zip"
            raise error(f"{where}: {kind}, an .npz {what} expected")
        budget = min(max_bytes, max(MAX_INFLATION * file_size, 1 << 20))
        out: Dict[str, np.ndarray] = {}
        member = ""
        try:
            with zipfile.ZipFile(f) as zf:
                infos = zf.infolist()
                if len(infos) > MAX_NPZ_MEMBERS:
                    raise error(f"{where}: {len(infos)} members, more than {MAX_NPZ_MEMBERS}")
                names = [i.filename for i in infos]
                if len(set(names)) != len(names):
                    raise error(f"{where}: a member name appears twice; the file is damaged or crafted")
                for info in infos:
                    member = info.filename
                    if not member.endswith(".npy"):
                        raise error(f"{where}: member {member[:60]!r} is not a .npy array")
                    if info.flag_bits & 0x1:
                        raise error(f"{where}: member {member[:60]!r} is encrypted")
                    with zf.open(info) as m:
                        dtype, shape, fortran, hbytes = _npy_header(m, f"{where}: {member[:60]}", error, dtypes)
                        nbytes = math.prod(shape) * dtype.itemsize
                        if nbytes + hbytes != info.file_size:
                            raise error(f"{where}: member {member[:60]!r} holds {info.file_size} bytes, its "
                                        f"header says {nbytes + hbytes}; the file is damaged")
                        if nbytes > budget:
                            raise error(f"{where}: arrays of more than {budget} bytes; more than this {what} "
                                        "can hold")
                        budget -= nbytes
                        buf = bytearray(nbytes)
                        view, got = memoryview(buf), 0
                        while got < nbytes:
                            n = m.readinto(view[got:])
                            if not n:
                                raise error(f"{where}: member {member[:60]!r} cut short")
                            got += n
                        if m.read(1):  # also makes zipfile check the CRC
                            raise error(f"{where}: member {member[:60]!r} runs past its header's size")
                    arr = np.frombuffer(buf, dtype).reshape(shape, order="F" if fortran else "C")
                    if not dtype.isnative:
                        arr = arr.astype(dtype.newbyteorder("="))
                    out[member[:-4]] = arr
        except ZIP_ERRORS as e:
            if isinstance(e, error):
                raise
            at = f" (member {member[:60]!r})" if member else ""
            article = "an" if what[:1] in "aeiou" or what.startswith("s2m") else "a"
            raise error(f"{where}: truncated or not {article} {what}{at} ({type(e).__name__}: {str(e)[:100]}); "
                        "copy or write it again") from None
    return out
