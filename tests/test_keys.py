"""Configuration keys and the precision type: parse and str round-trip on every spelling the
shipped profiles, telemetry and summaries use; bad text fails naming it; one precision tuple."""

from __future__ import annotations

import json
from importlib import resources

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.adaptation.keys import PRECISIONS, ConfigKey, parse_precision
from common.adaptation.profile import builtin_names, load_profile


def _shipped_keys() -> list[tuple[str, str]]:
    """(profile, key spelling) of every configuration in the shipped JSON files, spelled from the
    raw JSON fields (not through ConfigProfile.key), the way the README and reports spell them."""
    out = []
    for name in builtin_names():
        raw = json.loads(
            (resources.files("common.adaptation") / "profiles" / f"{name}.json").read_text()
        )
        for c in raw["configs"]:
            if c.get("mode", "hybrid") == "onboard":
                out.append((name, f"onboard,{c['precision']}"))
            else:
                out.append((name, f"split={c['split']},{c['precision']}"))
    return out


SHIPPED = _shipped_keys()


def test_the_shipped_profiles_have_hybrid_and_onboard_keys():
    spellings = {k for _, k in SHIPPED}
    assert "split=3,fp16" in spellings and "onboard,fp16" in spellings
    assert len(SHIPPED) >= 30


@pytest.mark.parametrize(("profile", "text"), SHIPPED)
def test_every_shipped_key_round_trips(profile, text):
    key = ConfigKey.parse(text)
    assert str(key) == text
    assert ConfigKey.parse(str(key)) == key


def test_profile_keys_are_config_keys_spelled_as_before():
    for name in builtin_names():
        prof = load_profile(name)
        for c in prof.configs:
            assert isinstance(c.key, ConfigKey)
            assert (c.key.split, c.key.precision, c.key.mode) == (c.split, c.precision, c.mode)
        assert sorted(str(c.key) for c in prof.configs) == sorted(
            k for p, k in SHIPPED if p == name
        )


def test_the_three_spellings():
    assert ConfigKey.parse("split=3,fp16") == ConfigKey.hybrid(3, "fp16") == ConfigKey(3, "fp16")
    onboard = ConfigKey.parse("onboard")
    assert onboard == ConfigKey.onboard() and onboard.precision is None and onboard.is_onboard
    assert str(onboard) == "onboard" and onboard.mode == "onboard"
    q = ConfigKey.parse("onboard,fp16")
    assert q == ConfigKey.onboard("fp16") and q.split is None and str(q) == "onboard,fp16"
    assert q != onboard  # a stated precision is part of the identity
    assert ConfigKey.parse("split=12,fp8").mode == "hybrid"


def test_keys_are_hashable_and_ordered_hybrid_by_split_then_precision_onboard_last():
    keys = [ConfigKey.parse(s) for s in ("onboard,fp8", "split=10,fp8", "split=2,fp8",
                                          "split=2,fp32", "onboard", "split=2,fp16")]  # fmt: skip
    assert [str(k) for k in sorted(keys)] == [
        "split=2,fp32", "split=2,fp16", "split=2,fp8", "split=10,fp8", "onboard", "onboard,fp8",
    ]  # fmt: skip
    table = {k: i for i, k in enumerate(keys)}
    assert table[ConfigKey.hybrid(10, "fp8")] == 1
    assert ConfigKey.hybrid(2, "fp8") < ConfigKey.onboard()
    with pytest.raises(TypeError):
        _ = ConfigKey.hybrid(2, "fp8") < "split=3,fp8"  # a key is not a string
    assert ConfigKey.hybrid(2, "fp8") != "split=2,fp8"


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "bad configuration key ''"),
        ("split=3", "bad configuration key 'split=3'"),
        ("split=3,fp4", "unknown precision 'fp4'"),
        ("split=0,fp16", "split=0,fp16"),
        ("split=03,fp16", "split=03,fp16"),
        ("split=-1,fp16", "split=-1,fp16"),
        ("Split=3,fp16", "Split=3,fp16"),
        (" split=3,fp16", "' split=3,fp16'"),
        ("split=3,fp16 ", "'split=3,fp16 '"),
        ("split=3;fp16", "split=3;fp16"),
        ("onboard,", "'onboard,'"),
        ("onboard,fp64", "unknown precision 'fp64'"),
        ("hybrid", "'hybrid'"),
    ],
)
def test_bad_text_is_a_value_error_naming_it(text, fragment):
    with pytest.raises(ValueError, match="configuration key") as exc:
        ConfigKey.parse(text)
    assert fragment in str(exc.value)


def test_errors_quote_long_input_bounded():
    text = "split=" + "9" * 5000 + ",fp16"
    with pytest.raises(ValueError) as exc:
        ConfigKey.parse(text)
    msg = str(exc.value)
    assert len(msg) < 300 and "more characters" in msg
    with pytest.raises(ValueError, match="a configuration key is a string"):
        ConfigKey.parse(3)  # type: ignore[arg-type]


def test_construction_is_validated():
    with pytest.raises(ValueError, match="needs a precision"):
        ConfigKey(3)
    with pytest.raises(ValueError, match="integer >= 1"):
        ConfigKey(0, "fp16")
    with pytest.raises(ValueError, match="integer >= 1"):
        ConfigKey(True, "fp16")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown precision 'bf16'"):
        ConfigKey(3, "bf16")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown precision"):
        ConfigKey.onboard("fp64")  # type: ignore[arg-type]


@given(
    split=st.integers(1, 999_999),
    precision=st.sampled_from(PRECISIONS),
    onboard=st.booleans(),
    stated=st.booleans(),
)
def test_round_trip_property(split, precision, onboard, stated):
    key = (
        ConfigKey.onboard(precision if stated else None) if onboard else ConfigKey(split, precision)
    )
    assert ConfigKey.parse(str(key)) == key
    assert hash(ConfigKey.parse(str(key))) == hash(key)


@given(st.text(max_size=40))
def test_parse_never_raises_anything_but_value_error(text):
    try:
        key = ConfigKey.parse(text)
    except ValueError:
        return
    assert str(key) == text  # whatever parses is canonical


def test_one_precision_tuple_everywhere():
    from common.codec import frame, quantization
    from common.perception.model import features
    from common.profiling.profiler import ProfileSettings

    assert PRECISIONS == ("fp32", "fp16", "fp8")
    assert quantization.PRECISIONS is PRECISIONS and frame.PRECISIONS is PRECISIONS
    assert features.PRECISIONS is PRECISIONS
    assert set(features.POLICIES) == set(PRECISIONS) == set(quantization.WIRE_DTYPES)
    assert ProfileSettings().precisions == PRECISIONS
    assert parse_precision("fp8") == "fp8"
    with pytest.raises(
        ValueError, match="unknown precision 'FP16'; expected one of fp32, fp16, fp8"
    ):
        parse_precision("FP16")
