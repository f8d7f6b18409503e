"""Stamped emulated frames (common/compute/stamped_frames.py): the bytes a fresh seal makes, any
slice of them, with the tag made only when a slice reaches it."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.adaptation.profile import load_profile
from common.codec.frame import FrameDecodeError, FrameDecoder, FrameEncoder
from common.codec.tag_memo import TagMemo
from common.compute.emulated import EmulatedVehicleEngine, emulated_limits
from common.compute.stamped_frames import FrameTemplate, StampedFrame

KEY = bytes(range(40, 72))
PROFILE = load_profile("paper")
HYBRID = [c for c in PROFILE.configs if c.mode == "hybrid"]


def engine(stamped: bool, vehicle_id: int = 3) -> EmulatedVehicleEngine:
    return EmulatedVehicleEngine(
        PROFILE, vehicle_id=vehicle_id, hmac_key=KEY, seed=0, stamped_frames=stamped
    )


EAGER, LAZY = engine(False), engine(True)

seqs = st.integers(1 << 32, (1 << 64) - 1)
times = st.floats(0, 4e9, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    config=st.sampled_from(HYBRID),
    seq=seqs,
    capture=times,
    send=times,
    cut=st.tuples(st.integers(0, 140_000), st.integers(0, 140_000)),
)
def test_a_stamped_frame_is_the_sealed_frame_and_any_slice_of_it(config, seq, capture, send, cut):
    kw = dict(seq=seq, split=config.split, precision=config.precision,
              capture_time=capture, send_time=send)  # fmt: skip
    eager = EAGER.encode(**kw).frame
    lazy = LAZY.encode(**kw).frame
    assert isinstance(lazy, StampedFrame) and isinstance(eager, bytes)
    assert len(lazy) == len(eager)
    a, b = sorted(cut)
    assert lazy[a:b] == eager[a:b]
    assert bytes(lazy) == eager


def test_the_tag_is_made_only_when_a_slice_reaches_it():
    config = HYBRID[0]
    frame = LAZY.encode(seq=1 << 50, split=config.split, precision=config.precision,
                        capture_time=1.8e9, send_time=1.8e9 + 0.01).frame  # fmt: skip
    assert isinstance(frame, StampedFrame)
    n = len(frame)
    frame[0:1400]
    frame[1400 : n - 32]
    assert not frame.tagged
    assert len(frame[n - 40 : n]) == 40 and frame.tagged
    with pytest.raises(TypeError):
        frame[3]


def test_values_the_template_cannot_stamp_are_sealed_in_full():
    config = HYBRID[1]
    # A seq below 2**32 is written narrower by msgpack: sealed as before, the same bytes.
    kw = dict(seq=12345, split=config.split, precision=config.precision, capture_time=1.8e9,
              send_time=1.8e9)  # fmt: skip
    lazy = LAZY.encode(**kw).frame
    assert isinstance(lazy, bytes) and lazy == EAGER.encode(**kw).frame
    # Without a key (a CRC instead of a tag) nothing is stamped either.
    tensors = EAGER.frames.tensors(config, EAGER.frames.elements(config))
    plain = FrameTemplate(FrameEncoder(EAGER.encoder.config), tensors, vehicle_id=1, meta={})
    assert not plain.stamped and plain.stamp(seq=1 << 40, capture_time=1.0, send_time=1.0) is None
    # A time the seal refuses is refused by the seal, not stamped.
    with pytest.raises(ValueError):
        LAZY.encode(**{**kw, "seq": 1 << 40, "capture_time": float("inf")})


def _memo_frame(memo: TagMemo) -> tuple[FrameDecoder, bytes]:
    """A stamped frame of vehicle 3 whose bytes are remembered in ``memo``, and a decoder."""
    eng = EmulatedVehicleEngine(
        PROFILE, vehicle_id=3, hmac_key=KEY, seed=0, stamped_frames=True, tag_memo=memo
    )
    c = HYBRID[0]
    res = eng.encode(seq=(1 << 40) + 5, split=c.split, precision=c.precision,
                     capture_time=1.8e9, send_time=1.8e9 + 0.01)  # fmt: skip
    limits = emulated_limits(PROFILE, authenticated=True, sizer=eng.frames)
    return FrameDecoder(limits, hmac_keys={3: KEY}, tag_memo=memo), bytes(res.frame)


def test_the_decoder_takes_the_remembered_tag_of_the_very_bytes_and_still_checks_it():
    memo = TagMemo()
    dec, data = _memo_frame(memo)
    key = KEY
    assert len(memo) == 1
    header, _ = dec.parse(data)
    assert (memo.hits, memo.misses, len(memo)) == (1, 0, 0) and header.vehicle_id == 3
    assert dec.parse(data)[0] == header  # taken once: computed again, the same header
    assert memo.misses == 1
    # A wrong tag on remembered bytes is refused as without the memo.
    bad = data[:-1] + bytes([data[-1] ^ 1])
    memo.remember(bad, len(bad) - 32, key, data[-32:])
    with pytest.raises(FrameDecodeError) as err:
        dec.parse(bad)
    assert err.value.reason == "bad_hmac" and memo.hits == 2


def test_equal_bytes_of_another_object_another_key_or_an_evicted_entry_miss():
    memo = TagMemo(capacity=1)
    _, data = _memo_frame(memo)
    key = KEY
    assert memo.take(bytes(bytearray(data)), len(data) - 32, key) is None  # equal, not the same
    assert memo.take(data, len(data) - 32, b"x" * 32) is None  # another key (entry removed)
    memo.remember(data, len(data) - 32, key, data[-32:])
    memo.remember(b"other", 1, key, b"t")  # evicts the first
    assert len(memo) == 1 and memo.take(data, len(data) - 32, key) is None
    with pytest.raises(ValueError):
        TagMemo(capacity=0)
