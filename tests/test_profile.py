from __future__ import annotations

import json
import math
import typing

import pytest
from pydantic import ValidationError

from common.adaptation.profile import (
    Component,
    ConfigProfile,
    Profile,
    ProfileError,
    Source,
    Timing,
    builtin_names,
    load_profile,
    parse_profile,
    save_profile,
)

PAPER_E2E = {  # the paper's end-to-end column (tab:delay_performance_breakdown), ms
    "split=1,fp32": 128.7, "split=2,fp32": 119.6, "split=3,fp32": 113.5, "split=4,fp32": 124.7,
    "split=5,fp32": 137.7, "split=1,fp16": 109.0, "split=2,fp16": 84.7, "split=3,fp16": 88.7,
    "split=4,fp16": 90.0, "split=5,fp16": 77.2, "split=1,fp8": 73.8, "split=2,fp8": 77.1,
    "split=3,fp8": 77.7, "split=4,fp8": 65.5, "split=5,fp8": 61.9,
}  # fmt: skip


@pytest.fixture(scope="module")
def paper():
    return load_profile("paper")


def test_paper_profile_is_builtin_with_15_hybrid_rows(paper):
    assert "paper" in builtin_names()
    assert paper.source.kind == "paper"
    assert paper.accuracy_metric.is_nds
    active = paper.active()
    assert [str(c.key) for c in active] == list(PAPER_E2E)
    assert all(c.mode == "hybrid" for c in active)


def test_paper_components_add_up_to_the_papers_end_to_end_column(paper):
    # Every component was transcribed: the six of each row sum to the table's total, up to the
    # paper's rounding (0.1 ms), except (split 5, fp8) whose components sum to 61.4 ms where the
    # paper's column says 61.9 ms (the paper's own discrepancy, noted in the profile).
    for c in paper.active():
        total = sum(comp.mean_ms for comp in c.components)
        assert c.measured_e2e.mean_ms == PAPER_E2E[str(c.key)]
        if str(c.key) == "split=5,fp8":
            assert total == pytest.approx(61.4)
            assert any("61.9" in n for n in c.notes)
        else:
            assert total == pytest.approx(PAPER_E2E[str(c.key)], abs=0.101), str(c.key)


def test_paper_cells(paper):
    by = {str(c.key): c for c in paper.configs}
    c = by["split=1,fp32"]
    assert (c.accuracy, c.payload_bits) == (0.52, 1_050_000)
    assert c.local_ms == pytest.approx(17.2 + 10.7)
    assert c.cloud_ms == pytest.approx(2.6 + 20.8)
    assert c.downlink_ms == 11.6
    assert c.component("v2c").mean_ms == 65.8 and c.component("v2c").stage == "uplink"
    fp16 = by["split=1,fp16"]
    dec = fp16.component("decompression")
    assert dec.mean_ms == 2.1 and "109.0" in dec.note
    assert by["split=5,fp8"].payload_bits == 410_000 and by["split=5,fp8"].accuracy == 0.43


def test_onboard_rows_are_off_by_default(paper):
    onboard = [c for c in paper.configs if c.mode == "onboard"]
    assert [str(c.key) for c in onboard] == ["onboard,fp32", "onboard,fp16", "onboard,fp8"]
    assert not any(c.enabled for c in onboard)
    enabled = paper.with_enabled(["onboard"])
    assert len(enabled.active()) == 18
    assert {str(c.key): c.local_ms for c in enabled.active() if c.mode == "onboard"} == {
        "onboard,fp32": 486,
        "onboard,fp16": 257,
        "onboard,fp8": 194,
    }


def test_round_trip_through_a_file(paper, tmp_path):
    path = tmp_path / "p.json"
    save_profile(paper, path)
    again = load_profile(path)
    assert again == paper


def _data(paper):
    return json.loads(paper.to_json())


def test_errors_name_the_field(paper):
    d = _data(paper)
    d["configs"][3]["accuracy"] = "high"
    with pytest.raises(
        ProfileError,
        match=r"p\.json: configs\[3\] \(split=4,fp32\): accuracy: Input should be a valid number",
    ):
        parse_profile(json.dumps(d), source="p.json")
    d = _data(paper)
    d["configs"][0]["components"][1]["mean_ms"] = -1
    with pytest.raises(
        ProfileError, match=r"configs\[0\] \(split=1,fp32\): components\[1\]\.mean_ms"
    ):
        parse_profile(json.dumps(d))
    d = _data(paper)
    d["configs"][0]["precision"] = "fp4"
    with pytest.raises(ProfileError, match=r"configs\[0\] \(split=1,fp4\): precision"):
        parse_profile(json.dumps(d))
    d = _data(paper)
    d["configs"][0]["colour"] = "red"
    with pytest.raises(ProfileError, match=r"configs\[0\] \(split=1,fp32\): colour: Extra inputs"):
        parse_profile(json.dumps(d))


def test_structural_errors(paper):
    with pytest.raises(ProfileError, match=r"f:1:2: not valid JSON"):
        parse_profile("{oops", source="f")
    with pytest.raises(ProfileError, match="format: expected 'bevsplit-profile'"):
        parse_profile("{}")
    d = _data(paper)
    d["version"] = 9
    with pytest.raises(ProfileError, match="version: this bevsplit reads version 1, got 9"):
        parse_profile(json.dumps(d))
    d["version"] = 1
    d["configs"] = []
    with pytest.raises(ProfileError, match="configs: the profile has no configurations"):
        parse_profile(json.dumps(d))
    d = _data(paper)
    d["configs"].append(d["configs"][0])
    with pytest.raises(ProfileError, match="split=1,fp32 appears twice"):
        parse_profile(json.dumps(d))
    d = _data(paper)
    d["accuracy_metric"]["name"] = "mAP-ish"
    with pytest.raises(ProfileError, match="must be 'NDS' or 'proxy:<name>'"):
        parse_profile(json.dumps(d))
    with pytest.raises(ProfileError, match="no such profile file, and not a built-in profile"):
        load_profile("no-such-profile")


# ------------------------------------------------------------------------ entries validated


def _set(path: tuple, value):
    def change(d):
        target = d["configs"][3]
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return change


BAD_ENTRIES = {
    "split 0": (_set(("split",), 0), "split: Input should be greater than or equal to 1"),
    "split -1": (_set(("split",), -1), "split: Input should be greater than or equal to 1"),
    "unknown precision": (_set(("precision",), "fp4"), "precision: Input should be 'fp32'"),
    "nan accuracy": (_set(("accuracy",), math.nan), "accuracy: Input should be a finite number"),
    "inf accuracy": (_set(("accuracy",), math.inf), "accuracy: Input should be a finite number"),
    "inf payload": (_set(("payload_bits",), math.inf), "payload_bits: Input should be a finite"),
    "negative payload": (_set(("payload_bits",), -8.0), "payload_bits: Input should be greater"),
    "nan latency": (
        _set(("components", 0, "mean_ms"), math.nan),
        "components[0].mean_ms: Input should be a finite number",
    ),
    "inf latency spread": (
        _set(("components", 1, "std_ms"), math.inf),
        "components[1].std_ms: Input should be a finite number",
    ),
    "negative latency": (
        _set(("components", 2, "mean_ms"), -1.0),
        "components[2].mean_ms: Input should be greater than or equal to 0",
    ),
    "nan fidelity": (_set(("fidelity",), {"iou": math.nan}), "fidelity.iou: Input should be a"),
}


@pytest.mark.parametrize("case", list(BAD_ENTRIES))
def test_a_bad_entry_is_one_error_naming_the_file_and_the_entry(paper, tmp_path, case):
    change, what = BAD_ENTRIES[case]
    d = _data(paper)
    change(d)
    key = f"split={d['configs'][3]['split']},{d['configs'][3]['precision']}"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))  # nan and inf as JSON's NaN and Infinity
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: configs[3] ({key}): {what}"), msg


def _floats(annotation) -> str | None:
    """ "float" for a (possibly optional, constrained) float, "map" for a dict of them."""
    if typing.get_origin(annotation) is typing.Annotated:
        return _floats(typing.get_args(annotation)[0])
    if annotation is float:
        return "float"
    if typing.get_origin(annotation) is dict:
        return "map" if _floats(typing.get_args(annotation)[1]) == "float" else None
    kinds = {_floats(a) for a in typing.get_args(annotation) if a is not type(None)}
    return kinds.pop() if len(kinds) == 1 else None


def test_profile_numbers_refuse_nan_and_inf_everywhere():
    """Every float field of every profile model (and every map of floats), found by looping over
    ``model_fields``: a new field is covered without a new test."""
    found = []
    for model in (Profile, ConfigProfile, Component, Timing, Source):
        for name, info in model.model_fields.items():
            kind = _floats(info.annotation)
            if kind is None:
                continue
            found.append(f"{model.__name__}.{name}")
            for bad in (math.inf, -math.inf, math.nan):
                value = {"x": bad} if kind == "map" else bad
                with pytest.raises(ValidationError) as err:
                    model.model_validate({name: value})
                finite = [e for e in err.value.errors() if e["loc"][:1] == (name,)]
                assert [e["type"] for e in finite] == ["finite_number"], (found[-1], bad, finite)
    assert len(found) >= 12, found


def test_an_entry_without_readable_fields_is_named_by_its_index(paper):
    d = _data(paper)
    d["configs"][2] = ["not", "an", "entry"]
    with pytest.raises(ProfileError, match=r"^p: configs\[2\]: Input should be a valid dict"):
        parse_profile(json.dumps(d), source="p")
    d = _data(paper)
    d["configs"][2]["split"] = "x" * 10_000
    d["configs"][2]["precision"] = "y" * 10_000
    with pytest.raises(ProfileError) as err:
        parse_profile(json.dumps(d), source="p")
    assert str(err.value).startswith("p: configs[2]: split: Input should be a valid integer")
    assert len(str(err.value)) < 1000


def test_a_split_beyond_every_model_loads_the_model_check_refuses_it(paper):
    """The profile knows no model: split 999 is checked against the model the vehicle runs
    (vehicle.checks, tested in test_settings_validation)."""
    d = _data(paper)
    d["configs"][3]["split"] = 999
    assert parse_profile(json.dumps(d)).configs[3].split == 999
