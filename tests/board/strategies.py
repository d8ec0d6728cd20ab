"""Hypothesis strategies for the board protocol: arrival sets, statuses, frames."""

from __future__ import annotations

import math

from hypothesis import strategies as st

from uwb_companion.model import MAX_RECEIVERS, ArrivalSet, RawCanFrame

U40 = (1 << 40) - 1

powers = st.one_of(st.just(math.nan), st.integers(-127, 127).map(float))


@st.composite
def arrival_sets(
    draw: st.DrawFn,
    *,
    spread_ticks: int = 32_000,
    near_wrap: bool = False,
    with_powers: bool = True,
) -> ArrivalSet:
    """A set whose timestamps lie within ``spread_ticks`` of a reference (so the classic
    encoding keeps every receiver); ``near_wrap`` puts the reference next to 2^40."""
    mask = draw(st.integers(1, 0xFF))
    lo = U40 - spread_ticks if near_wrap else 0
    base = draw(st.integers(lo, U40))
    ticks = []
    for i in range(MAX_RECEIVERS):
        if mask >> i & 1:
            ticks.append((base + draw(st.integers(0, spread_ticks))) & U40)
        else:
            ticks.append(0)
    rxp = fpp = None
    if with_powers:
        rxp = tuple(draw(powers) if mask >> i & 1 else math.nan for i in range(MAX_RECEIVERS))
        fpp = tuple(draw(powers) if mask >> i & 1 else math.nan for i in range(MAX_RECEIVERS))
    return ArrivalSet(
        emitter_id=draw(st.integers(0, 0xFFFF)),
        seq=draw(st.integers(0, 0xFF)),
        host_time_ns=draw(st.integers(0, 1 << 60)),
        rx_mask=mask,
        ticks=tuple(ticks),
        rx_power_dbm=rxp,
        fp_power_dbm=fpp,
        board_seq=draw(st.integers(0, 0xFF)),
    )


@st.composite
def raw_frames(draw: st.DrawFn, base_id: int = 0x300) -> RawCanFrame:
    """Any frame: ids near and far from ``base_id``, any payload, any flags."""
    aid = draw(
        st.one_of(
            st.integers(base_id, base_id + 0x21),
            st.integers(0, 0x7FF),
            st.integers(0, (1 << 29) - 1),
        )
    )
    fd = draw(st.booleans())
    data = draw(st.binary(min_size=0, max_size=64 if fd else 8))
    return RawCanFrame(
        arbitration_id=aid,
        data=data,
        host_time_ns=draw(st.integers(0, 1 << 62)),
        is_fd=fd,
        is_extended_id=draw(st.booleans())
        if aid > 0x7FF
        else draw(st.sampled_from([False] * 9 + [True])),
        is_error_frame=draw(st.sampled_from([False] * 19 + [True])),
        is_remote_frame=draw(st.sampled_from([False] * 19 + [True])),
    )
