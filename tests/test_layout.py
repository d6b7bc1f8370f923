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
