"""Hypothesis strategies and sample records shared by the protocol tests and the fuzz of a
running slave: valid, random and mutated payloads."""

from __future__ import annotations

import math
import random

import msgpack
from hypothesis import strategies as st

from common.protocol import MAX_PAYLOAD_BYTES, MasterState, encode

MASTER = MasterState(
    7,
    123,
    0.007,
    7_000_000,
    (0.1, -0.2),
    (1.0, 0.5),
    (0.1, -0.2),
    (1.7, 0.3),
    (0.1, 0.2),
    (3.0, -1.0),
)


def body(**changes: object) -> bytes:
    d = {"v": 1, "kind": "master_state", **dict(zip(MASTER._fields, MASTER, strict=True))}
    for key, value in changes.items():
        if value is ...:
            del d[key]
        else:
            d[key] = value
    return msgpack.packb(d)


valid = st.builds(
    lambda seq, x: encode(MASTER._replace(seq=seq, x_m=(x, 0.5))),
    st.integers(0, 2**40),
    st.floats(-10, 10),
)
anything = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text()
    | st.binary(),
    lambda children: (
        st.lists(children, max_size=6) | st.dictionaries(st.text(), children, max_size=6)
    ),
    max_leaves=20,
)  # fmt: skip
FIELDS = [*MASTER._fields, "v", "kind"]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid master_state with one field removed, replaced or made nasty, or its bytes
    flipped or cut."""
    how = draw(st.sampled_from(["drop", "replace", "nasty", "flip", "cut"]))
    if how == "drop":
        return body(**{draw(st.sampled_from(FIELDS)): ...})
    if how == "replace":
        return body(**{draw(st.sampled_from(FIELDS)): draw(anything)})
    if how == "nasty":
        value = draw(st.sampled_from([math.nan, -math.inf, 1e300, -(2**63), 2**64 - 1]))
        field = draw(st.sampled_from(["x_m", "dq_radps", "t_sim_s", "seq", "ddx_mps2"]))
        return body(**{field: [value, 0.0] if field.endswith(("_m", "ps", "ps2")) else value})
    raw = bytearray(encode(MASTER))
    if how == "flip":
        i = draw(st.integers(0, len(raw) * 8 - 1))
        raw[i // 8] ^= 1 << (i % 8)
        return bytes(raw)
    return bytes(raw[: draw(st.integers(0, len(raw) - 1))])


payloads = (
    st.binary(max_size=MAX_PAYLOAD_BYTES + 64)
    | anything.map(lambda o: msgpack.packb(o, use_bin_type=True))
    | mutated()
    | valid
)


# -- mutants: many payloads for each one hypothesis draws ----------------------------------

# each drawn payload goes out as it is and as this many byte-level mutants of it: drawing
# costs hypothesis ~2 ms a payload on a slow VM (10 000 drawn: 20-28 s a test), mutating it
# a few µs
MUTANTS = 4
# bytes a fuzzer sets on purpose: the edges of a byte and msgpack's type markers (nil, the
# never-used 0xc1, true, bin/str/array/map headers, float64, uint64, int64, the largest
# fixstr, and fixarray and fixmap headers)
EDGE_BYTES = bytes(
    [0x00, 0x01, 0x7F, 0x80, 0xFF, 0xC0, 0xC1, 0xC3, 0xC6, 0xCB, 0xCF, 0xD3, 0xDB, 0xDD, 0xDF,
     0x90, 0x9F, 0x8F, 0xBF]
)  # fmt: skip


def mutate(data: bytes, rng: random.Random, other: bytes = b"") -> bytes:
    """One or two stacked byte-level mutations of `data`, as a fuzzer's havoc stage makes
    them: a bit flipped or a byte set to an edge value (half of them: msgpack fails on most
    changes of length, these reach the record checks), a cut, bytes inserted, deleted or
    repeated, or the tail spliced from `other`."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 2)):
        if not out:
            out = bytearray(rng.randbytes(rng.randint(1, 16)))
            continue
        i = rng.randrange(len(out))
        how = rng.choice((0, 0, 1, 1, 1, 2, 3, 4, 5, 6))
        if how == 0:
            out[i] ^= 1 << rng.randrange(8)
        elif how == 1:
            out[i] = rng.choice(EDGE_BYTES)
        elif how == 2:
            del out[i:]
        elif how == 3:
            out[i:i] = rng.randbytes(rng.randint(1, 8))
        elif how == 4:
            del out[i : i + rng.randint(1, 8)]
        elif how == 5:
            out[i:i] = out[i : rng.randint(i + 1, len(out))]
        else:
            out[i:] = other[rng.randint(0, len(other)) :]
    return bytes(out)


def with_mutants(batch: list[bytes], seed: int, n: int = MUTANTS) -> list[bytes]:
    """Each payload of the batch followed by n mutants of it (seeded: the same batch and
    seed give the same payloads), spliced with the batch's other payloads."""
    rng = random.Random(seed)
    out = []
    for i, payload in enumerate(batch):
        out.append(payload)
        out += [mutate(payload, rng, batch[i - 1]) for _ in range(n)]
    return out


def mutated_batches(base: st.SearchStrategy[bytes], drawn: int) -> st.SearchStrategy[list[bytes]]:
    """Lists of drawn * (1 + MUTANTS) payloads: `drawn` from base, each with its mutants."""
    return st.builds(
        with_mutants, st.lists(base, min_size=drawn, max_size=drawn), st.integers(0, 2**32 - 1)
    )
