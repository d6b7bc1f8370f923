"""Zero-lag Butterworth and gap filling (tensorhand.filtering) on signals of known spectrum.

The expected gains come from the analytic response of a bilinear (digital) Butterworth low-pass run forward and
backward, |H(f)|² = 1 / (1 + (tan(πf/fs) / tan(πfc/fs))^(2n)), not from scipy's filter design.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tensorhand.errors import InputError
from tensorhand.filtering import (FilterSpec, butterworth_filtfilt, contiguous_runs, fill_gaps, filter_angles_table,
                                  min_run_length, butterworth_sos, parse_filter)


def zero_lag_gain(f, fc, fs, order):
    return 1.0 / (1.0 + (np.tan(np.pi * f / fs) / np.tan(np.pi * fc / fs)) ** (2 * order))


def sine_fit(y, t, f):
    """Amplitude and phase of the f-Hz component (least squares on sin, cos)."""
    A = np.stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)], 1)
    (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    return np.hypot(a, b), np.arctan2(b, a)


def test_issue_check_2hz_kept_20hz_removed_at_30fps():
    """The issue's check: 2 Hz sine + 20 Hz noise sampled at 30 fps, filtered at 6 Hz."""
    fs, n = 30.0, 600
    t = np.arange(n) / fs
    rng = np.random.default_rng(0)
    signal = 10.0 * np.sin(2 * np.pi * 2 * t + 0.3)
    noise = 3.0 * np.sin(2 * np.pi * 20 * t + rng.uniform(0, 2 * np.pi))  # aliases to 10 Hz at 30 fps
    y, short = butterworth_filtfilt((signal + noise)[:, None], fs, parse_filter("butterworth:6"))
    y = y[:, 0]
    assert not short.any()
    core = slice(60, n - 60)  # away from the ends (filtfilt's edge transient)
    amp, _ = sine_fit(y[core], t[core], 2.0)
    assert abs(amp / 10.0 - 1) < 0.01
    # power of what remains at the (aliased) noise frequency, against the noise's own
    amp_n, _ = sine_fit(y[core], t[core], 10.0)
    assert (amp_n / 3.0) ** 2 < 0.05


@pytest.mark.parametrize("f, order", [(1.0, 4), (20.0, 4), (12.0, 2), (8.0, 4)])
def test_gain_matches_the_theory(f, order):
    fs, fc, n = 100.0, 10.0, 4000
    t = np.arange(n) / fs
    x = np.sin(2 * np.pi * f * t)
    y, _ = butterworth_filtfilt(x[:, None], fs, FilterSpec("butterworth", fc, order))
    core = slice(500, n - 500)
    amp, phase = sine_fit(y[core, 0], t[core], f)
    g = zero_lag_gain(f, fc, fs, order)
    assert amp == pytest.approx(g, rel=1e-3, abs=1e-6)
    if f == 1.0:
        assert amp > 0.999  # 1 Hz passes
    if g > 1e-3:  # zero lag: the component keeps its phase
        assert abs(phase) < 1e-3


def test_zero_lag_peak_of_a_pulse_stays_put():
    fs = 50.0
    t = np.arange(500) / fs
    x = np.exp(-0.5 * ((t - 5.0) / 0.3) ** 2)
    y, _ = butterworth_filtfilt(x[:, None], fs, parse_filter("butterworth:3"))
    assert int(np.argmax(y[:, 0])) == int(np.argmax(x))


def test_gaps_stay_gaps_and_runs_are_filtered_separately():
    fs = 30.0
    n = 200
    t = np.arange(n) / fs
    x = np.sin(2 * np.pi * 1.0 * t) + 0.2 * np.sin(2 * np.pi * 12 * t)
    x = np.stack([x, x], 1)
    x[80:90, 0] = np.nan  # a gap in column 0
    spec = parse_filter("butterworth:6")
    y, short = butterworth_filtfilt(x, fs, spec)
    assert np.isnan(y[80:90, 0]).all() and np.isfinite(y[:80, 0]).all() and np.isfinite(y[90:, 0]).all()
    # each run is filtered as if it were the whole series: nothing of one side leaks across the gap
    left, _ = butterworth_filtfilt(x[:80, :1], fs, spec)
    right, _ = butterworth_filtfilt(x[90:, :1], fs, spec)
    np.testing.assert_allclose(y[:80, 0], left[:, 0], atol=1e-12)
    np.testing.assert_allclose(y[90:, 0], right[:, 0], atol=1e-12)
    assert not short.any()


def test_runs_too_short_are_left_raw_and_flagged():
    fs = 30.0
    spec = parse_filter("butterworth:6")
    m = min_run_length(butterworth_sos(spec, fs))
    assert m == 16  # order 4: padlen 15 (scipy's default), one more sample needed
    x = np.full((100, 1), np.nan)
    x[10:10 + m - 1, 0] = np.arange(m - 1.0) ** 2  # one sample too short
    x[40:40 + m, 0] = np.arange(m) ** 2.0  # just long enough
    y, short = butterworth_filtfilt(x, fs, spec)
    np.testing.assert_array_equal(y[10:10 + m - 1, 0], x[10:10 + m - 1, 0])
    assert short[10:10 + m - 1, 0].all() and short.sum() == m - 1
    assert not np.allclose(y[40:40 + m, 0], x[40:40 + m, 0])


def test_fill_gaps_pchip_and_linear_only_short_interior_gaps():
    t = np.arange(60, dtype=float)
    x = np.stack([np.sin(t / 6.0), t * 2.0 + 1.0], 1)
    x[:2, 0] = np.nan  # leading gap: never filled
    x[20:23, 0] = np.nan  # 3 frames: filled with --fill-gaps 3
    x[40:45, 0] = np.nan  # 5 frames: kept
    x[10:13, 1] = np.nan  # linear data
    y, filled = fill_gaps(x, 3, "pchip")
    assert filled[20:23, 0].all() and filled[10:13, 1].all() and filled.sum() == 6
    assert np.isnan(y[:2, 0]).all() and np.isnan(y[40:45, 0]).all()
    np.testing.assert_allclose(y[20:23, 0], np.sin(t[20:23] / 6.0), atol=6e-3)  # smooth truth recovered
    np.testing.assert_allclose(y[10:13, 1], t[10:13] * 2.0 + 1.0, atol=1e-9)  # a line stays a line
    yl, fl = fill_gaps(x, 3, "linear")
    np.testing.assert_array_equal(fl, filled)
    np.testing.assert_allclose(yl[21, 0], np.interp(21, [19, 23], x[[19, 23], 0]))
    y0, f0 = fill_gaps(x, 0)
    assert not f0.any() and np.array_equal(np.isnan(y0), np.isnan(x))


def test_contiguous_runs():
    v = np.array([[1, 1, 0, 1, 1], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], bool).T
    s, e, c = contiguous_runs(v)
    assert list(zip(s, e, c)) == [(0, 2, 0), (3, 5, 0), (0, 5, 2)]


@pytest.mark.parametrize("text", ["butterworth", "butterworth:x", "butterworth:-1", "gauss:6", "butterworth:6:0",
                                  "butterworth:6:a", "butterworth:6:4:1"])
def test_bad_specs_name_the_option(text):
    with pytest.raises(InputError, match="--filter"):
        parse_filter(text)


def test_cutoff_at_or_above_nyquist_refused():
    x = np.zeros((50, 1))
    for fc in (15.0, 20.0):
        with pytest.raises(InputError, match="--filter.*Nyquist"):
            butterworth_filtfilt(x, 30.0, FilterSpec("butterworth", fc))
    assert parse_filter("butterworth:6") == FilterSpec("butterworth", 6.0, 4)
    assert parse_filter("butterworth:6:2") == FilterSpec("butterworth", 6.0, 2)


def test_angles_table_keeps_raw_and_adds_filtered():
    fs, n = 30.0, 120
    t = np.arange(n) / fs
    rows = []
    rng = np.random.default_rng(1)
    for joint in ("index_PIPJ", "wrist"):
        for method in ("pos", "fused"):
            v = 20 * np.sin(2 * np.pi * 1.0 * t) + rng.normal(0, 1, n)
            v[50:53] = np.nan
            rows.append(pd.DataFrame({"frame": np.arange(n), "time_s": t, "joint": joint, "dof": "flex_ext",
                                      "method": method, "variant": "x", "angle_deg": v, "n_cameras": 2}))
    df = pd.concat(rows, ignore_index=True).sample(frac=1.0, random_state=0)  # any row order
    out, rep = filter_angles_table(df, fs, parse_filter("butterworth:6"))
    np.testing.assert_array_equal(out["angle_deg"].to_numpy(), df["angle_deg"].to_numpy())  # raw kept
    assert (out.index == df.index).all()
    one = out[(out.joint == "wrist") & (out.method == "fused")].sort_values("frame")
    ref, _ = butterworth_filtfilt(one["angle_deg"].to_numpy()[:, None], fs, parse_filter("butterworth:6"))
    np.testing.assert_allclose(one["angle_filtered_deg"].to_numpy(), ref[:, 0], equal_nan=True)
    assert one["angle_filtered_deg"].iloc[50:53].isna().all()
    assert rep["filter"]["cutoff_hz"] == 6.0 and rep["short_run_samples"] == 0
    out2, rep2 = filter_angles_table(df, fs, parse_filter("butterworth:6"), max_gap=3)
    assert out2["angle_filtered_deg"].notna().all() and rep2["filled_samples"] == 12


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 120), st.floats(0.0, 0.6), st.integers(0, 4))
def test_property_gaps_kept_short_runs_raw_constants_kept(seed, n, p_nan, max_gap):
    """Any NaN pattern: without filling the NaN mask is unchanged; with filling only interior gaps ≤ max_gap
    close; samples of runs shorter than filtfilt's minimum are the raw ones; a constant stays constant."""
    rng = np.random.default_rng(seed)
    x = np.full((n, 3), 7.5)
    x[:, 1] = rng.normal(size=n)
    x[rng.random((n, 3)) < p_nan] = np.nan
    spec = parse_filter("butterworth:4")
    y, short = butterworth_filtfilt(x, 30.0, spec)
    np.testing.assert_array_equal(np.isnan(y), np.isnan(x))
    np.testing.assert_array_equal(y[short], x[short])
    fin = np.isfinite(x[:, 0])
    np.testing.assert_allclose(y[fin, 0], 7.5, atol=1e-9)  # DC gain 1, odd padding keeps a constant
    s, e, c = contiguous_runs(np.isfinite(x))
    long_run = np.zeros(x.shape, bool)
    for a, b, k in zip(s, e, c):
        long_run[a:b, k] = (b - a) >= min_run_length(butterworth_sos(spec, 30.0))
    np.testing.assert_array_equal(short, np.isfinite(x) & ~long_run)
    z, filled = fill_gaps(x, max_gap)
    assert not (filled & np.isfinite(x)).any()
    np.testing.assert_array_equal(z[~filled], x[~filled])
    gs, ge, gc = contiguous_runs(np.isnan(x))
    for a, b, k in zip(gs, ge, gc):
        expect = a > 0 and b < n and b - a <= max_gap
        assert filled[a:b, k].all() == expect and filled[a:b, k].any() == expect
