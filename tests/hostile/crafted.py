"""Hostile inputs, generated: torch zip checkpoints (pickles written opcode by opcode), configs and
bundles, each small on disk and built to make a naive reader allocate, hang, recurse or crash.

Every `*_cases(folder)` function writes its files under `folder` and returns [(name, path)].
Nothing here needs torch: the pickles are assembled from opcodes.
"""
from __future__ import annotations

import io
import json
import os
import struct
import zipfile
from pathlib import Path
from typing import Callable, Dict, List, Sequence, Tuple

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DEMO_BUNDLE = REPO / "s2m_embedded" / "data" / "demo.s2m.npz"
Case = Tuple[str, Path]


# --- pickle assembly --------------------------------------------------------------------------------

def p_global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def p_str(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def p_int(n: int) -> bytes:
    if 0 <= n < 256:
        return b"K" + bytes([n])
    if -(2**31) <= n < 2**31:
        return b"J" + struct.pack("<i", n)
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw  # LONG1


def p_tuple(items: Sequence[bytes]) -> bytes:
    return b"(" + b"".join(items) + b"t"


def p_storage(key: str, numel: int, stype: str = "FloatStorage") -> bytes:
    return p_tuple([p_str("storage"), p_global("torch", stype), p_str(key), p_str("cpu"), p_int(numel)]) + b"Q"


def p_tensor(key: str, numel: int, size: Sequence[int], stride: Sequence[int], offset: int = 0,
             stype: str = "FloatStorage") -> bytes:
    args = [p_storage(key, numel, stype), p_int(offset), p_tuple([p_int(n) for n in size]),
            p_tuple([p_int(s) for s in stride]), b"\x89", p_global("collections", "OrderedDict") + b")R"]
    return p_global("torch._utils", "_rebuild_tensor_v2") + p_tuple(args) + b"R"


def p_state_dict(entries: Sequence[Tuple[str, bytes]]) -> bytes:
    body = b"".join(p_str(k) + v for k, v in entries)
    return b"\x80\x02" + p_global("collections", "OrderedDict") + b")R" + b"(" + body + b"u."


def write_checkpoint(path: Path, pickle_bytes: bytes, storages: Dict[str, bytes], *, top: str = "archive",
                     byteorder: bytes | None = b"little", compression: int = zipfile.ZIP_STORED,
                     extra: Sequence[Tuple[str, bytes]] = ()) -> Path:
    import warnings

    with warnings.catch_warnings(), zipfile.ZipFile(path, "w", compression) as zf:
        warnings.simplefilter("ignore")  # duplicate names are one of the crafted cases
        zf.writestr(f"{top}/data.pkl", pickle_bytes)
        if byteorder is not None:
            zf.writestr(f"{top}/byteorder", byteorder)
        for key, raw in storages.items():
            zf.writestr(f"{top}/data/{key}", raw)
        for name, raw in extra:
            zf.writestr(name, raw)
    return path


def valid_checkpoint(path: Path) -> Path:
    """A two-tensor state dict with a normalizer_id, as torch.save would write it."""
    w = np.arange(12, dtype=np.float32)
    nid = np.array([7], np.int64)
    pkl = p_state_dict([("layer.weight", p_tensor("0", 12, (3, 4), (4, 1))),
                        ("layer.bias", p_tensor("0", 12, (4,), (1,), offset=8)),
                        ("normalizer_id", p_tensor("1", 1, (), (), stype="LongStorage"))])
    return write_checkpoint(path, pkl, {"0": w.tobytes(), "1": nid.tobytes()})


def _patch_zip_member(path: Path, member: str, *, method: int | None = None, flags: int | None = None) -> None:
    """Rewrite a member's compression method or flag bits in both its local and central headers."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    for sig, method_at, flags_at, name_at in ((b"PK\x03\x04", 8, 6, 30), (b"PK\x01\x02", 10, 8, 46)):
        at = 0
        while (at := data.find(sig, at)) >= 0:
            if data[at + name_at: at + name_at + len(name)] == name:
                if method is not None:
                    data[at + method_at: at + method_at + 2] = struct.pack("<H", method)
                if flags is not None:
                    data[at + flags_at: at + flags_at + 2] = struct.pack("<H", flags)
            at += 4
    path.write_bytes(bytes(data))


def checkpoint_cases(folder: Path) -> List[Case]:
    folder.mkdir(parents=True, exist_ok=True)
    cases: List[Case] = []

    def add(name: str, make: Callable[[Path], object]) -> None:
        path = folder / f"{name}.pth"
        make(path)
        cases.append((name, path))

    sixteen = np.zeros(16, np.float32).tobytes()
    add("stride0_40000sq", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 16, (40000, 40000), (0, 0)))]), {"0": sixteen}))
    add("numel_past_storage", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 1 << 30, (1 << 30,), (1,)))]), {"0": sixteen}))
    add("size_2pow64", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 16, (2**64, 2**64), (1, 1)))]), {"0": sixteen}))
    add("stride_2pow64", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 16, (2, 2), (2**64, 1)))]), {"0": sixteen}))
    add("offset_negative", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 16, (2,), (1,), offset=-8))]), {"0": sixteen}))
    add("numel_negative", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", -1, (2,), (1,)))]), {"0": sixteen}))
    add("dims_64", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 16, (1,) * 64, (1,) * 64))]), {"0": sixteen}))
    # one storage viewed whole by many tensors: each copy would cost the storage again
    big = np.zeros(1 << 18, np.float32).tobytes()
    add("many_views_of_one_storage", lambda p: write_checkpoint(
        p, p_state_dict([(f"w{i}", p_tensor("0", 1 << 18, (1 << 18,), (1,))) for i in range(2000)]), {"0": big}))
    add("long_binput_2pow28", lambda p: write_checkpoint(
        p, b"\x80\x02" + b"N" + b"r" + struct.pack("<I", 1 << 28) + b".", {}))
    add("long_binget_2pow31", lambda p: write_checkpoint(
        p, b"\x80\x02" + b"j" + struct.pack("<I", 1 << 31) + b".", {}))
    add("put_text_huge", lambda p: write_checkpoint(p, b"\x80\x02N" + b"p99999999999999999999\n.", {}))
    add("binunicode8_2pow62", lambda p: write_checkpoint(
        p, b"\x80\x04\x8d" + struct.pack("<Q", 1 << 62) + b"abc.", {}))
    add("binbytes8_2pow64m1", lambda p: write_checkpoint(
        p, b"\x80\x04\x8e" + struct.pack("<Q", 2**64 - 1) + b"abc.", {}))
    add("frame_2pow60", lambda p: write_checkpoint(p, b"\x80\x04\x95" + struct.pack("<Q", 1 << 60) + b"N.", {}))
    add("nested_lists_100k", lambda p: write_checkpoint(p, b"\x80\x02" + b"(" * 100000 + b"l" * 100000 + b".", {}))
    add("nested_tuples_200k", lambda p: write_checkpoint(p, b"\x80\x02" + b"N\x85" * 200000 + b".", {}))
    add("nested_in_storage_ref", lambda p: write_checkpoint(
        p, b"\x80\x02" + b"N\x85" * 100000 + b"Q.", {}))
    add("deep_memo_chain", lambda p: write_checkpoint(
        p, b"\x80\x02]q\x00" + b"".join(b"]h" + bytes([0]) + b"a" + b"q\x00" for _ in range(50000)) + b".", {}))
    add("unknown_opcode", lambda p: write_checkpoint(p, b"\x80\x02\xff.", {}))
    add("truncated_pickle", lambda p: write_checkpoint(p, p_state_dict([("w", p_tensor("0", 16, (4,), (1,)))])[:-9],
                                                       {"0": sixteen}))
    add("global_os_system", lambda p: write_checkpoint(
        p, b"\x80\x02" + p_global("os", "system") + p_tuple([p_str("true")]) + b"R.", {}))
    add("storage_type_called", lambda p: write_checkpoint(
        p, b"\x80\x02" + p_global("torch", "FloatStorage") + b")R.", {}))
    add("storage_missing", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("9", 16, (4,), (1,)))]), {"0": sixteen}))
    add("storage_shorter_than_numel", lambda p: write_checkpoint(
        p, p_state_dict([("w", p_tensor("0", 1 << 20, (4,), (1,)))]), {"0": sixteen}))
    # 3 MB of deflated zeros that inflate to 3 GB: numel says 16, the member says more
    def deflate_bomb(p: Path, numel: int) -> None:
        write_checkpoint(p, p_state_dict([("w", p_tensor("0", numel, (4,), (1,)))]), {"0": b"\0" * (16 << 20)},
                         compression=zipfile.ZIP_DEFLATED)
    add("deflated_member_bigger_than_numel", lambda p: deflate_bomb(p, 16))
    add("deflated_member_numel_16MiB", lambda p: deflate_bomb(p, 4 << 20))
    add("byteorder_garbage", lambda p: write_checkpoint(p, p_state_dict([]), {}, byteorder=b"\xff\xfe\x00garbage"))
    add("byteorder_huge", lambda p: write_checkpoint(p, p_state_dict([]), {}, byteorder=b"little" * 100000))
    add("byteorder_twice", lambda p: write_checkpoint(p, p_state_dict([]), {}, byteorder=b"big",
                                                      extra=[("archive/byteorder", b"little")]))

    def odd_member(p: Path, method: int = 0, flags: int | None = None, compression: int = zipfile.ZIP_STORED) -> None:
        write_checkpoint(p, p_state_dict([("w", p_tensor("0", 16, (4,), (1,)))]), {"0": sixteen},
                         compression=compression)
        _patch_zip_member(p, "archive/data/0", method=method, flags=flags)
    add("member_method_99", lambda p: odd_member(p, 99))
    add("member_encrypted", lambda p: odd_member(p, 0, flags=1))
    add("member_lzma_label_on_stored", lambda p: odd_member(p, zipfile.ZIP_LZMA))
    add("member_bzip2_label_on_stored", lambda p: odd_member(p, zipfile.ZIP_BZIP2))
    add("member_deflate_label_on_stored", lambda p: odd_member(p, zipfile.ZIP_DEFLATED))
    add("pickle_member_huge", lambda p: write_checkpoint(p, b"\x80\x02" + b"N0" * (1 << 20) + b"N.", {}))

    def cut(p: Path) -> None:
        valid_checkpoint(p)
        p.write_bytes(p.read_bytes()[:-30])
    add("truncated_zip", cut)

    def zip64_sizes(p: Path) -> None:
        valid_checkpoint(p)
        data = bytearray(p.read_bytes())
        at = data.rfind(b"PK\x05\x06")
        data[at + 12: at + 16] = b"\xff\xff\xff\xff"  # central directory size: 2^32-1
        p.write_bytes(bytes(data))
    add("eocd_cd_size_huge", zip64_sizes)
    add("not_a_zip", lambda p: p.write_bytes(b"\x80\x02N." + b"\0" * 100))
    add("legacy_magic", lambda p: p.write_bytes(b"\x80\x02\x8a\x0alZ\xfc\x9cF\xf9 j\xa8P\x19."))
    add("empty_file", lambda p: p.write_bytes(b""))
    add("state_dict_int_keys", lambda p: write_checkpoint(
        p, b"\x80\x02}(K\x01K\x02u.", {}))

    for name, target in (("symlink_dev_zero", "/dev/zero"), ("symlink_dev_urandom", "/dev/urandom")):
        path = folder / f"{name}.pth"
        os.symlink(target, path)
        cases.append((name, path))
    fifo = folder / "fifo.pth"
    os.mkfifo(fifo)
    cases.append(("fifo", fifo))
    (folder / "a_directory.pth").mkdir()
    cases.append(("directory", folder / "a_directory.pth"))
    return cases


# --- configs -----------------------------------------------------------------------------------------

AUTHORS_CONFIG = {
    "input_dim": 50, "input_T": 100, "output_dim": 66, "hidden_dim": 256, "num_layers": 2,
    "transformer_n_heads": 4, "transformer_d_ff": 512, "diffusion_T": 200, "prediction_mode": "x0",
    "p_uncond": 0.2, "model_type": "transformer", "normalizer": "default",
}


def config_cases(folder: Path) -> List[Case]:
    """Model directories whose copy_config.json is hostile (the checkpoints are never reached)."""
    cases: List[Case] = []

    def add(name: str, text: str | None = None, **changes: object) -> Path:
        d = folder / name
        d.mkdir(parents=True)
        if text is None:
            text = json.dumps({**AUTHORS_CONFIG, **changes})
        (d / "copy_config.json").write_text(text)
        cases.append((name, d))
        return d

    add("num_layers_1e7", num_layers=10_000_000)
    add("num_layers_1e6", num_layers=1_000_000)
    add("hidden_dim_2pow40", hidden_dim=2**40, transformer_n_heads=8)
    add("d_ff_1e9", transformer_d_ff=10**9)
    add("diffusion_T_1e9", diffusion_T=10**9)
    add("input_T_2pow62", input_T=2**62)
    add("params_over_limit", hidden_dim=4096, transformer_n_heads=8, num_layers=64, transformer_d_ff=32768)
    add("num_layers_float", num_layers=2.0)
    add("num_layers_bool", num_layers=True)
    add("num_layers_nan", text=json.dumps(AUTHORS_CONFIG).replace('"num_layers": 2', '"num_layers": NaN'))
    add("digits_5000", text=json.dumps(AUTHORS_CONFIG).replace('"num_layers": 2', '"num_layers": ' + "9" * 5000))
    add("nested_100k", text="[" * 100_000 + "]" * 100_000)
    add("nested_in_value", text=json.dumps(AUTHORS_CONFIG)[:-1] + ', "x": ' + "{\"a\":" * 50000 + "1" + "}" * 50000
        + "}")
    add("a_list", text="[1, 2, 3]")
    add("not_utf8", text="")
    (folder / "not_utf8" / "copy_config.json").write_bytes(b"\xff\xfe{\x00}")
    add("huge_text", text=" " * (2 << 20) + "{}")
    add("missing_keys", text="{}")
    d = folder / "symlink_dev_zero"
    d.mkdir()
    os.symlink("/dev/zero", d / "copy_config.json")
    cases.append(("symlink_dev_zero", d))
    d = folder / "fifo"
    d.mkdir()
    os.mkfifo(d / "copy_config.json")
    cases.append(("fifo", d))
    return cases


# --- bundles -----------------------------------------------------------------------------------------

def npy_bytes(descr: str, shape: object, payload: bytes = b"", fortran: bool = False, version: int = 1) -> bytes:
    header = repr({"descr": descr, "fortran_order": fortran, "shape": shape}).encode("latin1")
    header += b" " * (-(len(header) + 11) % 64) + b"\n"
    size = struct.pack("<H", len(header)) if version == 1 else struct.pack("<I", len(header))
    return b"\x93NUMPY" + bytes([version, 0]) + size + header + payload


def demo_members() -> Dict[str, bytes]:
    """The demo bundle's members, raw (name -> .npy bytes)."""
    with zipfile.ZipFile(DEMO_BUNDLE) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def write_npz(path: Path, members: Dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", compression) as zf:
        for name, raw in members.items():
            zf.writestr(name, raw)
    return path


def manifest_member(manifest: object) -> bytes:
    raw = np.frombuffer(json.dumps(manifest).encode(), np.uint8)
    buf = io.BytesIO()
    np.save(buf, raw)
    return buf.getvalue()


def demo_manifest() -> dict:
    with np.load(DEMO_BUNDLE) as npz:
        return json.loads(bytes(npz["__manifest__"]))


def bundle_cases(folder: Path, only: Sequence[str] | None = None) -> List[Case]:
    """The crafted bundles (just the cases named in `only`, if given)."""
    folder.mkdir(parents=True, exist_ok=True)
    cases: List[Case] = []
    members = demo_members()
    manifest = demo_manifest()

    def add(name: str, make: Callable[[Path], object]) -> None:
        if only is not None and name not in only:
            return
        path = folder / f"{name}.s2m.npz"
        make(path)
        cases.append((name, path))

    def with_manifest(m: object) -> Callable[[Path], object]:
        return lambda p: write_npz(p, {**members, "__manifest__.npy": manifest_member(m)})

    def with_member(name: str, raw: bytes, compression: int = zipfile.ZIP_STORED) -> Callable[[Path], object]:
        return lambda p: write_npz(p, {**members, name: raw}, compression)

    # a tiny deflated member whose header claims 2^40 floats (np.load allocates before reading)
    add("npy_shape_2pow40_deflated", lambda p: write_npz(
        p, {"__manifest__.npy": members["__manifest__.npy"],
            "model/x.npy": npy_bytes("<f4", (1 << 20, 1 << 20), b"\0" * (8 << 20))}, zipfile.ZIP_DEFLATED))
    add("npy_shape_500M_deflated_payload", lambda p: write_npz(
        p, {"model/x.npy": npy_bytes("<f4", (500_000_000,), b"\0" * (64 << 20))}, zipfile.ZIP_DEFLATED))
    add("npy_header_says_more_than_member", with_member("model/x.npy", npy_bytes("<f4", (1 << 28,), b"\0" * 64)))
    add("npy_shape_2pow64", with_member("model/x.npy", npy_bytes("<f4", (2**64, 2**64), b"\0" * 64)))
    add("npy_shape_negative", with_member("model/x.npy", npy_bytes("<f4", (-1,), b"\0" * 64)))
    add("npy_object_dtype", with_member("model/x.npy", npy_bytes("|O", (1,), b"\0" * 8)))
    add("npy_structured_dtype", with_member("model/x.npy", npy_bytes("[('a', '<f4')]", (1,), b"\0" * 4)))
    add("npy_header_nested", with_member("model/x.npy", npy_bytes("<f4", (1,))[:10] + b"(" * 5000))
    add("npy_header_huge_v2", with_member("model/x.npy", b"\x93NUMPY\x02\x00" + struct.pack("<I", 1 << 31) + b"{"))
    add("npy_bad_magic", with_member("model/x.npy", b"garbage" * 10))
    add("npy_float64_weights", with_member("model/temporal_pe.positional_encoding.npy",
                                           npy_bytes("<f8", (100, 128), b"\0" * 8 * 100 * 128)))
    add("member_not_npy", with_member("model/readme.txt", b"hello"))
    add("member_pickle_npy", with_member("model/x.npy", b"\x80\x04\x95" + b"\0" * 40))
    add("manifest_a_list", with_manifest([1, 2, 3]))
    add("manifest_string", with_manifest("s2m-bundle"))
    add("manifest_nested", lambda p: write_npz(p, {**members, "__manifest__.npy": npy_bytes(
        "|u1", (200_001,), b"[" * 100_000 + b"1" + b"]" * 100_000)}))
    add("manifest_not_utf8", lambda p: write_npz(p, {**members, "__manifest__.npy": npy_bytes(
        "|u1", (4,), b"\xff\xfe\xfd\xfc")}))
    add("manifest_float32", lambda p: write_npz(p, {**members, "__manifest__.npy": npy_bytes(
        "<f4", (2,), b"\0" * 8)}))
    add("missing_normalizer_id", with_manifest({k: v for k, v in manifest.items() if k != "normalizer_id"}))
    add("normalizer_id_string", with_manifest({**manifest, "normalizer_id": "7"}))
    add("missing_normalizer", with_manifest({k: v for k, v in manifest.items() if k != "normalizer"}))
    add("normalizer_std_zero", with_manifest(
        {**manifest, "normalizer": {**manifest["normalizer"], "insoles_std": [0.0] * 50}}))
    add("normalizer_mean_1e300", with_manifest(
        {**manifest, "normalizer": {**manifest["normalizer"], "poses_mean": [1e300] * 66}}))
    add("normalizer_strings", with_manifest(
        {**manifest, "normalizer": {**manifest["normalizer"], "poses_mean": ["a"] * 66}}))
    add("sources_a_list", with_manifest({**manifest, "sources": ["model.pth"]}))
    add("sources_no_sha", with_manifest({**manifest, "sources": {"model.pth": {"bytes": 3}}}))
    add("sources_sha_int", with_manifest({**manifest, "sources": {"model.pth": {"sha256": 5}}}))
    add("config_num_layers_1e7", with_manifest({**manifest, "config": {**manifest["config"], "num_layers": 10**7}}))
    add("config_a_list", with_manifest({**manifest, "config": [1]}))
    add("version_list", with_manifest({**manifest, "version": [1]}))
    add("no_manifest", lambda p: write_npz(p, {k: v for k, v in members.items() if k != "__manifest__.npy"}))
    add("nan_weight", lambda p: write_npz(p, {**members, "model_trans/linear.bias.npy": npy_bytes(
        "<f4", (3,), np.full(3, np.nan, np.float32).tobytes())}))
    add("duplicate_member", lambda p: write_npz(p, members) and _append_duplicate(p, "model_trans/linear.bias.npy"))
    add("plain_npy", lambda p: p.write_bytes(npy_bytes("<f4", (4,), b"\0" * 16)))
    add("truncated", lambda p: p.write_bytes(DEMO_BUNDLE.read_bytes()[: DEMO_BUNDLE.stat().st_size // 3]))
    add("empty", lambda p: p.write_bytes(b""))
    for name, method, flags in (("member_method_99", 99, None), ("member_encrypted", None, 1),
                                ("member_lzma_label", zipfile.ZIP_LZMA, None),
                                ("member_bzip2_label", zipfile.ZIP_BZIP2, None)):
        def patched(p: Path, method: int | None = method, flags: int | None = flags) -> None:
            write_npz(p, members)
            _patch_zip_member(p, "model_trans/linear.bias.npy", method=method, flags=flags)
        add(name, patched)

    def crc(p: Path) -> None:
        write_npz(p, members)
        data = bytearray(p.read_bytes())
        at = data.find(b"linear.bias.npy")
        data[at + 100] ^= 0xFF
        p.write_bytes(bytes(data))
    add("flipped_byte", crc)
    if only is None or "symlink_dev_zero" in only:
        os.symlink("/dev/zero", folder / "symlink_dev_zero.s2m.npz")
        cases.append(("symlink_dev_zero", folder / "symlink_dev_zero.s2m.npz"))
    if only is None or "fifo" in only:
        os.mkfifo(folder / "fifo.s2m.npz")
        cases.append(("fifo", folder / "fifo.s2m.npz"))
    return cases


def _append_duplicate(path: Path, member: str) -> bool:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with zipfile.ZipFile(path, "a") as zf:
            zf.writestr(member, npy_bytes("<f4", (3,), b"\0" * 12))
    return True
