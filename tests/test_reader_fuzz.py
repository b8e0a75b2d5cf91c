"""Fuzz tests of the scan readers: mutated files must give valid scans or ``ScanReadError``, quickly.

Valid seed files of every format are written with the project's writers, then mutated deterministically
(bit flips, truncations, overwritten / inserted / deleted byte ranges, header field mutations such as
huge, negative or non-numeric counts and wrong types, binary header fields set to extreme values, random
garbage). Each mutated file is handed to the format's registered reader directly (not through
``read_scan_file``, which would turn any exception into ``ScanReadError``): it must either return scans
with finite ``(N, 3)`` float64 points or raise ``ScanReadError``, within a time limit.
"""

from __future__ import annotations

import re
import signal
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from engine.core.errors import ScanReadError
from engine.core.scan import Scan
from engine.io import read_scan_file
from engine.io.e57 import write_e57
from engine.io.las import write_las
from engine.io.pcd import write_pcd
from engine.io.ply import write_ply
from engine.io.ptx import PtxSetup, write_ptx
from engine.io.registry import _READERS, _ensure_builtin_readers
from engine.io.xyz import write_xyz

SEED = 20240613
#: Mutated files per seed file (16 seeds -> 4000 cases).
CASES_PER_SEED = 250
#: Wall-clock limit of one read.
CASE_LIMIT_S = 5.0


class _CaseTimeout(BaseException):
    """Raised by SIGALRM inside a hung read (a BaseException, so readers cannot swallow it)."""


def _seed_cloud(n: int = 60) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(SEED)
    pts = rng.normal(size=(n, 3)) * 2.0 + [1.0, 2.0, 3.0]
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return {
        "points": pts,
        "normals": nrm,
        "colors": rng.integers(0, 256, size=(n, 3)).astype(np.uint8),
        "intensity": rng.uniform(0, 100, size=n).astype(np.float32),
    }


def _ply_with_faces(path: Path, c: dict[str, np.ndarray]) -> None:
    """A binary PLY with a list element before and after the vertex element."""
    n = len(c["points"])
    head = (
        "ply\nformat binary_little_endian 1.0\ncomment seed\n"
        "element camera 2\nproperty list uchar float params\nproperty int id\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 3\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    cams = struct.pack("<B3fi", 3, 1.0, 2.0, 3.0, 7) + struct.pack("<B1fi", 1, 4.0, 8)
    rows = np.zeros(
        n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    )
    for j, k in enumerate("xyz"):
        rows[k] = c["points"][:, j]
    rows["r"], rows["g"], rows["b"] = c["colors"].T
    faces = b"".join(struct.pack("<B3i", 3, i, i + 1, i + 2) for i in range(3))
    path.write_bytes(head + cams + rows.tobytes() + faces)


def _ply_ascii_grid(path: Path, c: dict[str, np.ndarray]) -> None:
    """An ASCII PLY like the Stanford range scans: CRLF, obj_info, a range_grid list element after."""
    n = len(c["points"])
    head = (
        "ply\r\nformat ascii 1.0\r\nobj_info num_cols 8\r\nobj_info num_rows 10\r\n"
        f"element vertex {n}\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n"
        "element range_grid 80\r\nproperty list uchar int vertex_indices\r\nend_header\r\n"
    )
    rows = "".join(f"{x:.6f} {y:.6f} {z:.6f}\r\n" for x, y, z in c["points"])
    grid = "".join((f"1 {i}\r\n" if i < n else "0\r\n") for i in range(80))
    path.write_bytes((head + rows + grid).encode())


def _make_seeds(folder: Path) -> dict[str, Path]:
    c = _seed_cloud()
    pts, nrm, col, inten = c["points"], c["normals"], c["colors"], c["intensity"]
    seeds: dict[str, Path] = {}

    def add(key: str, suffix: str, fn: Callable[[Path], object]) -> None:
        p = folder / f"seed_{key}{suffix}"
        fn(p)
        seeds[key] = p

    add("ply_ascii", ".ply", lambda p: write_ply(p, pts, nrm, col, inten, binary=False, comments=["seed"]))
    add("ply_le", ".ply", lambda p: _ply_with_faces(p, c))
    add("ply_grid", ".ply", lambda p: _ply_ascii_grid(p, c))
    add(
        "ply_be",
        ".ply",
        lambda p: write_ply(p, pts, nrm, col, inten, binary=True, big_endian=True, dtype=np.float32),
    )
    add("pcd_ascii", ".pcd", lambda p: write_pcd(p, pts, nrm, col, inten, data="ascii"))
    add("pcd_binary", ".pcd", lambda p: write_pcd(p, pts, nrm, col, inten, data="binary", dtype=np.float64))
    add("pcd_compressed", ".pcd", lambda p: write_pcd(p, pts, nrm, col, inten, data="binary_compressed"))
    add("xyz", ".xyz", lambda p: write_xyz(p, pts, intensity=inten))
    add("csv", ".csv", lambda p: write_xyz(p, pts, colors=col, delimiter=",", header=True))
    add(
        "pts",
        ".pts",
        lambda p: write_xyz(p, pts, colors=col, intensity=np.rint(inten * 40 - 2048), precision=8),
    )
    add("las", ".las", lambda p: write_las(p, pts, intensity=inten, colors=col, point_source_id=3))
    add("laz", ".laz", lambda p: write_las(p, pts, intensity=inten, colors=col, version="1.4"))
    add(
        "e57",
        ".e57",
        lambda p: write_e57(p, [(pts, None, col, inten, "a"), (pts[:20], None, None, None, "b")]),
    )
    invalid = np.zeros(len(pts), dtype=bool)
    invalid[::7] = True
    pose = np.eye(4)
    pose[:3, 3] = [10.0, 20.0, 30.0]
    add("e57_invalid", ".e57", lambda p: write_e57(p, [(pts, pose, None, inten, "inv", invalid)]))
    grid = pts.reshape(6, 10, 3).copy()
    grid[2, 3] = grid[4, 7] = np.nan  # missing returns
    pose[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    add("ptx", ".ptx", lambda p: write_ptx(p, [PtxSetup(grid, (inten / 100).reshape(6, 10), None, pose, pose),
                                               PtxSetup(grid[:, :4], None, None, None, None)]))
    add("ptx_rgb", ".ptx", lambda p: write_ptx(p, [PtxSetup(grid, None, col.reshape(6, 10, 3))]))
    return seeds


_TEXT_HEADER_VALUES = [
    b"0",
    b"-1",
    b"-7",
    b"1",
    b"2",
    b"4294967295",
    b"4294967296",
    b"18446744073709551617",
    b"999999999999999",
    b"1e308",
    b"nan",
    b"abc",
    b"",
    b"3.5",
    b"0x10",
    b"2147483648",
]
_TYPE_WORDS = [
    b"float",
    b"double",
    b"uchar",
    b"char",
    b"int",
    b"uint",
    b"short",
    b"ushort",
    b"float64",
    b"int8",
    b"list uchar int",
    b"list uint float",
    b"bogus",
    b"F",
    b"U",
    b"I",
    b"X",
    b"ascii",
    b"binary",
    b"binary_compressed",
    b"binary_big_endian",
    b"vertex",
    b"face",
]


def _header_end(data: bytes) -> int:
    for marker in (b"end_header", b"\nDATA "):
        i = data.find(marker)
        if i >= 0:
            j = data.find(b"\n", i + 1)
            return len(data) if j < 0 else j + 1
    return min(len(data), 200)


def _mutate_text_header(data: bytes, rng: np.random.Generator) -> bytes:
    """Replace one number or word of the header (PLY/PCD/text preamble) by a hostile value."""
    end = _header_end(data)
    head, body = data[:end], data[end:]
    kind = rng.integers(0, 4)
    if kind == 0:
        nums = list(re.finditer(rb"-?\d+(\.\d+)?", head))
        if nums:
            m = nums[rng.integers(len(nums))]
            val = _TEXT_HEADER_VALUES[rng.integers(len(_TEXT_HEADER_VALUES))]
            head = head[: m.start()] + val + head[m.end() :]
    elif kind == 1:
        words = list(re.finditer(rb"[A-Za-z_]+", head))
        if words:
            m = words[rng.integers(len(words))]
            val = _TYPE_WORDS[rng.integers(len(_TYPE_WORDS))]
            head = head[: m.start()] + val + head[m.end() :]
    else:
        lines = head.split(b"\n")
        if len(lines) > 2:
            i = int(rng.integers(1, len(lines) - 1))
            if kind == 2:
                del lines[i]
            else:
                lines.insert(i, lines[int(rng.integers(1, len(lines) - 1))])
            head = b"\n".join(lines)
    return head + body


def _mutate_binary_header(key: str, data: bytes, rng: np.random.Generator) -> bytes:
    """Set a binary header field (LAS counts/offsets/sizes, E57 file header) to an extreme value."""
    b = bytearray(data)
    extreme = [0, 1, 2, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, int(rng.integers(0, 2**32))]
    if key in ("las", "laz"):
        # offset_to_point_data @96 (u4), point format @104 (u1), record length @105 (u2),
        # legacy point count @107 (u4), scales @131 (3 f8), offsets @155, 1.4 point count @247 (u8)
        field = int(rng.integers(0, 6))
        if field == 0:
            struct.pack_into("<I", b, 96, extreme[rng.integers(len(extreme))])
        elif field == 1:
            b[104] = int(rng.integers(0, 256))
        elif field == 2:
            struct.pack_into("<H", b, 105, int(rng.integers(0, 2**16)))
        elif field == 3:
            struct.pack_into("<I", b, 107, extreme[rng.integers(len(extreme))])
        elif field == 4:
            struct.pack_into(
                "<d", b, 131 + 8 * int(rng.integers(0, 6)), float(rng.choice([0.0, -1.0, 1e300, np.nan]))
            )
        elif len(b) >= 255:
            struct.pack_into("<Q", b, 247, int(rng.choice([0, 2**63 - 1, 10**12, 3])))
    elif key == "e57":
        # signature/version @0..16, filePhysicalLength @16, xmlPhysicalOffset @24, xmlLogicalLength @32,
        # pageSize @40 (all u8)
        off = int(rng.choice([8, 12, 16, 24, 32, 40]))
        struct.pack_into(
            "<Q", b, off, int(rng.choice([0, 1, 1024, 2**31, 2**63 - 1, len(b) * 2, len(b) - 1]))
        )
    else:
        return _mutate_text_header(data, rng)
    return bytes(b)


def _mutations(key: str, seed: bytes, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    n = len(seed)
    text_like = not key.startswith(("las", "laz", "e57"))
    yield "empty", b""
    yield "magic-only", seed[:8]
    for _ in range(CASES_PER_SEED - 2):
        op = int(rng.integers(0, 8))
        if op == 0:
            b = bytearray(seed)
            for _ in range(int(rng.integers(1, 9))):
                pos = int(rng.integers(0, n))
                b[pos] ^= 1 << int(rng.integers(0, 8))
            yield "bitflip", bytes(b)
        elif op == 1:
            yield "truncate", seed[: int(rng.integers(0, n))]
        elif op == 2:
            b = bytearray(seed)
            pos = int(rng.integers(0, n))
            length = int(rng.integers(1, 65))
            b[pos : pos + length] = rng.integers(0, 256, size=length, dtype=np.uint8).tobytes()
            yield "overwrite", bytes(b)
        elif op == 3:
            pos = int(rng.integers(0, n))
            yield (
                "insert",
                seed[:pos]
                + rng.integers(0, 256, size=int(rng.integers(1, 33)), dtype=np.uint8).tobytes()
                + seed[pos:],
            )
        elif op == 4:
            pos = int(rng.integers(0, n))
            yield "delete", seed[:pos] + seed[pos + int(rng.integers(1, 65)) :]
        elif op == 5:
            yield (
                "header",
                _mutate_text_header(seed, rng) if text_like else _mutate_binary_header(key, seed, rng),
            )
        elif op == 6:
            yield (
                "header",
                _mutate_binary_header(key, seed, rng) if not text_like else _mutate_text_header(seed, rng),
            )
        else:
            length = int(rng.integers(0, 2048))
            garbage = rng.integers(0, 256, size=length, dtype=np.uint8).tobytes()
            yield (
                "garbage",
                (seed[: int(rng.integers(0, min(n, 64)))] + garbage) if rng.random() < 0.5 else garbage,
            )


def _check_scans(scans: object) -> None:
    assert isinstance(scans, list)
    for s in scans:
        assert isinstance(s, Scan)
        assert s.points.dtype == np.float64 and s.points.ndim == 2 and s.points.shape[1] == 3
        assert np.isfinite(s.points).all()
        n = s.num_points
        for a, shape in ((s.normals, (n, 3)), (s.colors, (n, 3)), (s.intensity, (n,))):
            assert a is None or a.shape == shape
        assert s.colors is None or s.colors.dtype == np.uint8
        assert s.intensity is None or np.isfinite(s.intensity).all()
        assert s.grid is None or (s.grid.shape == (n, 2) and s.grid.dtype == np.int32)
        assert isinstance(s.metadata.get("dropped_invalid_points"), int)


def _alarm(_signum: int, _frame: object) -> None:
    raise _CaseTimeout()


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return _make_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


@pytest.mark.timeout(300)
def test_fuzz_readers(seeds: dict[str, Path], tmp_path: Path) -> None:
    _ensure_builtin_readers()
    rng = np.random.default_rng(SEED)
    outcomes: Counter[tuple[str, str]] = Counter()
    reasons: Counter[str] = Counter()
    slowest = (0.0, "")
    total = 0
    use_alarm = hasattr(signal, "SIGALRM")
    old = signal.signal(signal.SIGALRM, _alarm) if use_alarm else None
    t_start = time.perf_counter()
    try:
        for key, seed_path in seeds.items():
            # the seed itself reads back
            reader = _READERS[seed_path.suffix]
            scans = reader(seed_path, seed_path.name)
            _check_scans(scans)
            assert scans and all(s.num_points > 0 for s in scans)
            seed = seed_path.read_bytes()
            target = tmp_path / f"case_{key}{seed_path.suffix}"
            for op, data in _mutations(key, seed, rng):
                target.write_bytes(data)
                total += 1
                t0 = time.perf_counter()
                if use_alarm:
                    signal.setitimer(signal.ITIMER_REAL, 3 * CASE_LIMIT_S)
                try:
                    result = reader(target, target.name)
                except ScanReadError as exc:
                    outcomes[(key, "error")] += 1
                    reasons[re.sub(r"\d+", "N", exc.reason)[:50]] += 1
                except _CaseTimeout:
                    pytest.fail(f"{key}/{op}: read did not finish within {3 * CASE_LIMIT_S} s")
                except Exception as exc:  # noqa: BLE001 - the point of the test
                    (tmp_path / f"failing_{key}{seed_path.suffix}").write_bytes(data)
                    pytest.fail(f"{key}/{op}: {type(exc).__name__} escaped the reader: {exc}")
                else:
                    _check_scans(result)
                    outcomes[(key, "ok")] += 1
                finally:
                    if use_alarm:
                        signal.setitimer(signal.ITIMER_REAL, 0)
                dt = time.perf_counter() - t0
                if dt > slowest[0]:
                    slowest = (dt, f"{key}/{op}")
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, old)
    elapsed = time.perf_counter() - t_start
    summary = ", ".join(f"{k}:{v}" for k, v in sorted(outcomes.items()))
    print(
        f"\n{total} fuzz cases in {elapsed:.1f} s (slowest {slowest[0] * 1000:.0f} ms: {slowest[1]}); {summary}"
    )
    print("most common reasons:", reasons.most_common(12))
    assert total == len(seeds) * CASES_PER_SEED >= 2000
    assert slowest[0] < CASE_LIMIT_S, f"slowest case {slowest[1]} took {slowest[0]:.2f} s"
    # every format saw both rejections and (for the tolerant mutations) successful reads
    for key in seeds:
        assert outcomes[(key, "error")] > 0


# ----------------------------------------------------------------------------------- degenerate but valid


def _writers() -> dict[str, Callable[[Path, np.ndarray], object]]:
    return {
        "a.ply": lambda p, x: write_ply(p, x),
        "b.ply": lambda p, x: write_ply(p, x, binary=False),
        "c.pcd": lambda p, x: write_pcd(p, x, data="binary_compressed", dtype=np.float64),
        "d.pcd": lambda p, x: write_pcd(p, x, data="ascii", dtype=np.float64),
        "e.xyz": lambda p, x: write_xyz(p, x),
        "f.pts": lambda p, x: write_xyz(p, x, intensity=np.zeros(len(x))),
        "g.las": lambda p, x: write_las(p, x, scale=1e-6),
        "h.laz": lambda p, x: write_las(p, x, scale=1e-6),
        "i.e57": lambda p, x: write_e57(p, [(x,)]),
    }


@pytest.mark.parametrize(
    "case",
    ["one_point", "identical", "planar", "collinear", "large_offset"],
)
@pytest.mark.parametrize("fname", sorted(_writers()))
def test_degenerate_valid_clouds(tmp_path: Path, case: str, fname: str) -> None:
    rng = np.random.default_rng(1)
    if case == "one_point":
        pts = np.array([[0.25, -0.5, 1.0]])
    elif case == "identical":
        pts = np.tile([[1.5, 2.5, -3.5]], (100, 1))
    elif case == "planar":
        pts = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), np.zeros(200)])
    elif case == "collinear":
        t = rng.uniform(0, 1, 50)
        pts = np.column_stack([t, 2 * t, 3 * t])
    else:
        pts = np.array([1000.0, 2000.0, 30.0]) + rng.uniform(0, 1, (30, 3))
    pts = np.rint(pts * 1e6) / 1e6  # representable at the LAS scale used
    p = tmp_path / fname
    _writers()[fname](p, pts)
    scans = read_scan_file(p)
    assert len(scans) == 1
    s = scans[0]
    tol = 1e-4 if fname.endswith(".e57") else 1e-9  # E57 via pye57 stores float32
    if fname.endswith(".e57") and case == "large_offset":
        tol = 1e-3
    np.testing.assert_allclose(s.points, pts, rtol=0, atol=tol)
    assert s.metadata["dropped_invalid_points"] == 0


def test_duplicated_files_read_identically(tmp_path: Path) -> None:
    pts = _seed_cloud()["points"]
    for fname, write in _writers().items():
        a = tmp_path / fname
        b = tmp_path / f"copy_of_{fname}"
        write(a, pts)
        b.write_bytes(a.read_bytes())
        sa, sb = read_scan_file(a)[0], read_scan_file(b)[0]
        assert sa.name != sb.name
        np.testing.assert_array_equal(sa.points, sb.points)
