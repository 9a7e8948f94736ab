"""XXH3-128 (seed 0, default secret) in pure Python, for inputs of 17 bytes or more.

rmw_zenoh_cpp names every entity by the XXH3-128 hash of its liveliness token (low 64
bits then high 64 bits, little endian) and puts that GID in each sample's attachment;
the bridge computes the same so ROS tools see one GID per publisher. Liveliness tokens
are always longer than 16 bytes, so the short-input branches of XXH3 are left out.
"""

from __future__ import annotations

import struct

M64 = (1 << 64) - 1
P32_1, P32_2, P32_3 = 0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D
P64_1, P64_2, P64_3 = 0x9E3779B185EBCA87, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9
P64_4, P64_5 = 0x85EBCA77C2B2AE63, 0x27D4EB2F165667C5
PRIME_MX1 = 0x165667919E3779F9
SECRET = bytes.fromhex(
    "b8fe6c3923a44bbe7c01812cf721ad1cded46de9839097db7240a4a4b7b3671f"
    "cb79e64eccc0e578825ad07dccff7221b8084674f743248ee03590e6813a264c"
    "3c2852bb91c300cb88d0658b1b532ea371644897a20df94e3819ef46a9deacd8"
    "a8fa763fe39c343ff9dcbbc7c70b4f1d8a51e04bcdb45931c89f7ec9d9787364"
    "eac5ac8334d3ebc3c581a0fffa1363eb170ddd51b7f0da49d316552629d4689e"
    "2b16be587d47a1fc8ff8b8d17ad031ce45cb3a8f95160428afd7fbcabb4b407e")
STRIPE, CONSUME = 64, 8
SECRET_SIZE_MIN, MIDSIZE_START, MIDSIZE_LAST = 136, 3, 17


def _r64(b: bytes, i: int) -> int:
    return struct.unpack_from("<Q", b, i)[0]


def _fold(a: int, b: int) -> int:
    p = a * b
    return (p ^ (p >> 64)) & M64


def _avalanche(h: int) -> int:
    h ^= h >> 37
    h = (h * PRIME_MX1) & M64
    return h ^ (h >> 32)


def _mix16(data: bytes, i: int, s: int) -> int:
    return _fold(_r64(data, i) ^ _r64(SECRET, s), _r64(data, i + 8) ^ _r64(SECRET, s + 8))


def _mix32(lo: int, hi: int, data: bytes, i1: int, i2: int, s: int) -> tuple[int, int]:
    lo = ((lo + _mix16(data, i1, s)) & M64) ^ ((_r64(data, i2) + _r64(data, i2 + 8)) & M64)
    hi = ((hi + _mix16(data, i2, s + 16)) & M64) ^ ((_r64(data, i1) + _r64(data, i1 + 8)) & M64)
    return lo, hi


def _finish(lo: int, hi: int, n: int) -> tuple[int, int]:
    low = (lo + hi) & M64
    high = (lo * P64_1 + hi * P64_4 + n * P64_2) & M64
    return _avalanche(low), (-_avalanche(high)) & M64


def _len_17to128(d: bytes) -> tuple[int, int]:
    n = len(d)
    lo, hi = (n * P64_1) & M64, 0
    if n > 32:
        if n > 64:
            if n > 96:
                lo, hi = _mix32(lo, hi, d, 48, n - 64, 96)
            lo, hi = _mix32(lo, hi, d, 32, n - 48, 64)
        lo, hi = _mix32(lo, hi, d, 16, n - 32, 32)
    lo, hi = _mix32(lo, hi, d, 0, n - 16, 0)
    return _finish(lo, hi, n)


def _len_129to240(d: bytes) -> tuple[int, int]:
    n = len(d)
    lo, hi = (n * P64_1) & M64, 0
    for i in range(32, 160, 32):
        lo, hi = _mix32(lo, hi, d, i - 32, i - 16, i - 32)
    lo, hi = _avalanche(lo), _avalanche(hi)
    for i in range(160, n + 1, 32):
        lo, hi = _mix32(lo, hi, d, i - 32, i - 16, MIDSIZE_START + i - 160)
    lo, hi = _mix32(lo, hi, d, n - 16, n - 32, SECRET_SIZE_MIN - MIDSIZE_LAST - 16)
    return _finish(lo, hi, n)


def _accumulate_512(acc: list[int], d: bytes, i: int, s: int) -> None:
    for lane in range(8):
        val = _r64(d, i + 8 * lane)
        key = val ^ _r64(SECRET, s + 8 * lane)
        acc[lane ^ 1] = (acc[lane ^ 1] + val) & M64
        acc[lane] = (acc[lane] + (key & 0xFFFFFFFF) * (key >> 32)) & M64


def _scramble(acc: list[int], s: int) -> None:
    for lane in range(8):
        a = acc[lane]
        a ^= a >> 47
        a ^= _r64(SECRET, s + 8 * lane)
        acc[lane] = (a * P32_1) & M64


def _merge(acc: list[int], s: int, start: int) -> int:
    r = start
    for i in range(4):
        r = (r + _fold(acc[2 * i] ^ _r64(SECRET, s + 16 * i),
                       acc[2 * i + 1] ^ _r64(SECRET, s + 16 * i + 8))) & M64
    return _avalanche(r)


def _long(d: bytes) -> tuple[int, int]:
    n = len(d)
    acc = [P32_3, P64_1, P64_2, P64_3, P64_4, P32_2, P64_5, P32_1]
    per_block = (len(SECRET) - STRIPE) // CONSUME
    block = STRIPE * per_block
    blocks = (n - 1) // block
    for b in range(blocks):
        for k in range(per_block):
            _accumulate_512(acc, d, b * block + k * STRIPE, k * CONSUME)
        _scramble(acc, len(SECRET) - STRIPE)
    for k in range(((n - 1) - block * blocks) // STRIPE):
        _accumulate_512(acc, d, blocks * block + k * STRIPE, k * CONSUME)
    _accumulate_512(acc, d, n - STRIPE, len(SECRET) - STRIPE - 7)
    low = _merge(acc, 11, (n * P64_1) & M64)
    high = _merge(acc, len(SECRET) - 64 - 11, ~(n * P64_2) & M64)
    return low, high


def xxh3_128(data: bytes) -> tuple[int, int]:
    """``(low64, high64)`` of XXH3-128 of ``data`` (17 bytes or more)."""
    d = bytes(data)
    if len(d) <= 16:
        raise ValueError(f"xxh3_128 here takes 17 bytes or more, got {len(d)}")
    if len(d) <= 128:
        return _len_17to128(d)
    if len(d) <= 240:
        return _len_129to240(d)
    return _long(d)


def gid(token: str) -> bytes:
    """rmw_zenoh's 16-byte GID of a liveliness token: XXH3-128, low then high, little endian."""
    low, high = xxh3_128(token.encode())
    return struct.pack("<QQ", low, high)
