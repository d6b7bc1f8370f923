"""The shared file readers and value checkers of tensorhand.io._files."""

import math

import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.io._files import as_int, as_number, check_keys, read_json, read_npz, read_text, read_yaml


@pytest.mark.parametrize("v", [True, False, "30", None, [1], {"a": 1}, float("nan"), float("inf"), 10 ** 400])
def test_as_number_refuses_what_is_not_a_finite_number(v):
    with pytest.raises(InputError, match="^where: expected"):
        as_number(v, "where")


def test_as_number_and_as_int_accept_numbers():
    assert as_number(3, "w") == 3.0 and as_number(np.float32(2.5), "w") == 2.5
    assert as_int(4.0, "w") == 4 and as_int(np.int64(7), "w") == 7
    for bad in (4.5, True, "4", None, math.inf):
        with pytest.raises(InputError, match="expected an integer"):
            as_int(bad, "w")
    with pytest.raises(InputError, match=r"in \[2, 5\]"):
        as_int(9, "w", low=2, high=5)


def test_check_keys_suggests_the_nearest_key():
    with pytest.raises(InputError, match=r"^f.yaml: unknown key 'limit_deg' \(did you mean 'limits_deg'\?\)"):
        check_keys({"limit_deg": 1}, ["limits_deg", "dofs"], "f.yaml")
    with pytest.raises(InputError, match=r"unknown key 3"):
        check_keys({3: 1}, ["limits_deg"], "f.yaml")
    with pytest.raises(InputError, match=r"missing key\(s\) \['dofs'\]"):
        check_keys({}, ["dofs"], "f.yaml", required=["dofs"])


def test_readers_name_the_file(tmp_path):
    p = tmp_path / "x.txt"
    for reader in (read_text, read_json, read_yaml, read_npz):
        with pytest.raises(InputError, match=f"^{p}: .*not found"):
            reader(p)
        with pytest.raises(InputError, match=f"^{tmp_path}: is a folder"):
            reader(tmp_path)
    p.write_bytes(b"\xef\xbb\xbf{\"a\": 1}")
    assert read_text(p) == '{"a": 1}' and read_json(p) == {"a": 1} and read_yaml(p) == {"a": 1}
    p.write_bytes(b"a: 2020-13-45\n")  # a timestamp PyYAML cannot construct
    with pytest.raises(InputError, match="not valid YAML"):
        read_yaml(p)
    p.write_bytes(b"[1" + b"9" * 5000 + b"]")
    with pytest.raises(InputError, match="too many digits"):
        read_json(p)
