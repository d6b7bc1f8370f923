import numpy as np
import pytest
import yaml

from tensorhand.errors import InputError
from tensorhand.layout import LAYOUT_DIR, load_layout


def test_default_layout_matches_spec_section_5():
    L = load_layout()
    assert L.handedness == "right" and len(L.segments) == 20 and len(L.marker_ids) == 40
    assert L.marker_ids == list(range(40))
    names = [j.name for j in L.joints]
    assert names[:3] == ["thumb_TMCJ", "thumb_MPJ", "thumb_IPJ"] and names[-1] == "wrist"
    assert {j.name for j in L.joints if "rad_uln" in j.dofs} == {
        "thumb_TMCJ", "index_MCPJ", "middle_MCPJ", "ring_MCPJ", "little_MCPJ", "wrist"}
    j = {j.name: j for j in L.joints}
    assert (j["thumb_TMCJ"].proximal, j["thumb_TMCJ"].distal) == ("MC2", "MC1")
    assert (j["wrist"].proximal, j["wrist"].distal) == ("FA", "MC3")


def test_left_layout_is_the_mirror():
    L, R = load_layout("left_hand"), load_layout("right_hand")
    assert L.handedness == "left" and L.handedness_sign == -1.0
    assert L.segments == R.segments and L.joints == R.joints


def test_indices_follow_marker_ids_order():
    L = load_layout()
    ids = np.arange(40)[::-1]
    idx = L.indices(ids)
    assert ids[idx.seg_prox[0]] == 0 and ids[idx.seg_dist[0]] == 1


def test_missing_ids_and_bad_files(tmp_path):
    with pytest.raises(InputError, match=r"marker IDs \[39\]"):
        load_layout().indices(np.arange(39))
    with pytest.raises(InputError, match="unknown layout"):
        load_layout("no_such_hand")
    d = yaml.safe_load((LAYOUT_DIR / "right_hand.yaml").read_text())
    d["joints"][0]["distal"] = "XX9"
    p = tmp_path / "l.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(InputError, match=r"joints\[0\] \(thumb_TMCJ\): segment 'XX9'"):
        load_layout(p)


def _bundled():
    return yaml.safe_load((LAYOUT_DIR / "right_hand.yaml").read_text())


def _set_joint(i, key, value):
    def f(d):
        d["joints"][i][key] = value
    return f


def _rename_joint_key(i, old, new):
    def f(d):
        d["joints"][i][new] = d["joints"][i].pop(old)
    return f


@pytest.mark.parametrize("change,words", [
    # the issue-10 typos: each was silently ignored (a joint lost rad_uln, limits vanished, the default frame used)
    (_rename_joint_key(0, "dofs", "dof"), ["joints[0] (thumb_TMCJ)", "'dof'", "did you mean 'dofs'"]),
    (_rename_joint_key(0, "limits_deg", "limit_deg"), ["joints[0]", "'limit_deg'", "did you mean 'limits_deg'"]),
    (lambda d: d.__setitem__("hand_frme", d.pop("hand_frame")), ["'hand_frme'", "did you mean 'hand_frame'"]),
    (lambda d: d["hand_frame"].__setitem__("x_segmnt", "MC3"), ["hand_frame", "'x_segmnt'", "'x_segment'"]),
    (lambda d: d["segments"]["MC1"].__setitem__("proximel", 0), ["segments.MC1", "'proximel'", "'proximal'"]),
    (lambda d: d["joints"][0]["limits_deg"].__setitem__("flex", [0, 1]), ["limits_deg", "'flex'", "'flex_ext'"]),
    (_set_joint(0, "dofs", "flex_ext"), ["joints[0] (thumb_TMCJ).dofs", "list"]),
    (_set_joint(0, "dofs", ["flex_ext", "flex_ext"]), ["dofs", "twice"]),
    (_set_joint(0, "dofs", ["flexion"]), ["unknown DOF", "flexion"]),
    (_set_joint(0, "limits_deg", {"flex_ext": ["a", 5]}), ["limits_deg.flex_ext", "string"]),
    (_set_joint(0, "limits_deg", {"flex_ext": [10, 5]}), ["limits_deg.flex_ext", "low < high"]),
    (_set_joint(0, "limits_deg", {"flex_ext": [True, 5]}), ["limits_deg.flex_ext", "boolean"]),
    (_set_joint(0, "limits_deg", {"flex_ext": [-1000, 5]}), ["limits_deg.flex_ext", "range"]),
    (_set_joint(0, "limits_deg", {"flex_ext": 5}), ["limits_deg.flex_ext", "[low, high]"]),
    (_set_joint(0, "name", 12), ["joints[0].name", "string"]),
    (_set_joint(0, "distal", "MC2"), ["same segment"]),
    (lambda d: d["segments"]["MC1"].__setitem__("proximal", "0"), ["segments.MC1.proximal", "integer", "string"]),
    (lambda d: d["segments"]["MC1"].__setitem__("proximal", 1.5), ["segments.MC1.proximal", "integer"]),
    (lambda d: d["segments"]["MC1"].__setitem__("distal", -1), ["segments.MC1.distal", ">= 0"]),
    (lambda d: d["segments"].__setitem__("MC1", [0, 1]), ["segments.MC1", "mapping"]),
    (lambda d: d.__setitem__("joints", {}), ["'joints'", "non-empty list"]),
    (lambda d: d.__setitem__("segments", None), ["'segments'", "non-empty mapping"]),
    (lambda d: d["hand_frame"].__setitem__("plane_segment", "MC3"), ["hand_frame", "must differ"]),
    (lambda d: d.__setitem__("handedness", "both"), ["handedness"]),
    (lambda d: d.pop("joints"), ["missing key(s) ['joints']"]),
])
def test_layout_yaml_is_strict(tmp_path, change, words):
    d = _bundled()
    change(d)
    p = tmp_path / "my_layout.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(InputError) as e:
        load_layout(p)
    msg = str(e.value)
    assert msg.startswith(str(p)), msg
    for w in words:
        assert w in msg, msg


def test_the_bundled_layouts_pass_the_strict_checks_and_round_trip(tmp_path):
    for name in ("right_hand", "left_hand"):
        L = load_layout(name)
        d = yaml.safe_load((LAYOUT_DIR / f"{name}.yaml").read_text())
        p = tmp_path / f"{name}.yaml"
        p.write_text(yaml.safe_dump(d))
        assert load_layout(p) == L  # the same layout from a rewritten file


@pytest.mark.parametrize("content,words", [
    (b"segments: [\n", ["not valid YAML", "line"]),
    (b"\x89PNG\r\n\x1a\n\x00\x00", ["not UTF-8"]),
    (b"- 1\n- 2\n", ["top level must be a mapping", "a list of 2"]),
    (b"", ["top level must be a mapping", "null"]),
    (b"a: !!python/object:os.system {}\n", ["not valid YAML"]),
])
def test_unreadable_layout_files(tmp_path, content, words):
    p = tmp_path / "l.yaml"
    p.write_bytes(content)
    with pytest.raises(InputError) as e:
        load_layout(p)
    for w in words:
        assert w in str(e.value), str(e.value)
