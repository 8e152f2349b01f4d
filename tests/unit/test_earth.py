import numpy as np
import pytest

from companion import earth


def test_somigliana_known_values():
    # known-answers.md item 10
    assert earth.gravity_n(0.0, 0.0)[2] == pytest.approx(9.7803253359, abs=1e-10)
    assert earth.gravity_n(np.pi / 2, 0.0)[2] == pytest.approx(9.8321849378, abs=1e-10)


def test_height_correction():
    # GE (1 - 1/a) is the first-order free-air value at 0.5 m; WGS-84's term adds
    # (f + m) / a * GE * 0.5 m * 2 = 1.0e-8 m/s^2, which bounds the difference.
    g = earth.gravity_n(0.0, 0.5)[2]
    assert abs(g - earth.G_EQUATOR * (1.0 - 1.0 / earth.A)) < 1.1e-8
    assert g < earth.G_EQUATOR
    # north component of normal gravity above the ellipsoid (Groves eq. 2.140)
    assert earth.gravity_n(np.radians(45.0), 1000.0)[0] == pytest.approx(-8.08e-6)


def test_radii_known_values():
    R_N, R_E = earth.radii(0.0)
    assert R_E == pytest.approx(earth.A, rel=1e-15)
    assert R_N == pytest.approx(earth.A * (1 - earth.E2), rel=1e-15)
    R_N, R_E = earth.radii(np.pi / 2)
    assert R_N == pytest.approx(R_E, rel=1e-15)


@pytest.mark.parametrize("lat_deg", [-70.0, 0.0, 30.0, 55.0])
def test_derivatives_against_finite_differences(lat_deg):
    lat, h, e = np.radians(lat_deg), 800.0, 1e-6
    d_lat = np.array(earth.radii(lat + e)) - np.array(earth.radii(lat - e))
    np.testing.assert_allclose(earth.radii_lat_derivatives(lat), d_lat / (2 * e), rtol=1e-6, atol=1e-3)
    dg_dlat, dg_dh = earth.gravity_n_derivatives(lat, h)
    np.testing.assert_allclose(dg_dlat, (earth.gravity_n(lat + e, h) - earth.gravity_n(lat - e, h)) / (2 * e),
                               atol=1e-9)
    np.testing.assert_allclose(dg_dh, (earth.gravity_n(lat, h + 1.0) - earth.gravity_n(lat, h - 1.0)) / 2.0,
                               atol=1e-12)


def test_lla_ecef_round_trip(rng):
    lla = np.column_stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-np.pi, np.pi, 200),
                           rng.uniform(-1e4, 1e5, 200)])
    back = earth.lla_from_ecef(earth.ecef_from_lla(lla))
    np.testing.assert_allclose(back[:, :2], lla[:, :2], rtol=0, atol=1e-13)  # 1e-13 rad = 0.6 um
    np.testing.assert_allclose(back[:, 2], lla[:, 2], rtol=0, atol=1e-6)


def test_single_points_match_the_array_paths(rng):
    # one point goes through float math (the service's per-output path), a stack through numpy:
    # the same formulas, so they agree to the rounding of ECEF coordinates (ulp of 6.4e6 m is
    # 0.9 nm; a difference of two such, 2 nm)
    lla = np.column_stack([rng.uniform(-1.5, 1.5, 50), rng.uniform(-np.pi, np.pi, 50),
                           rng.uniform(-1e4, 1e5, 50)])
    ref = np.array([np.radians(55.0), np.radians(37.0), 150.0])
    r_e, r_n = earth.ecef_from_lla(lla), earth.ned_from_lla(lla, ref)
    back = earth.lla_from_ecef(r_e)
    from_ned = earth.lla_from_ned(r_n, ref)
    C = earth.C_en(lla[:, 0], lla[:, 1])
    for k in range(len(lla)):
        np.testing.assert_allclose(earth.ecef_from_lla(lla[k]), r_e[k], rtol=0, atol=2e-9)
        np.testing.assert_allclose(earth.ned_from_lla(lla[k], ref), r_n[k], rtol=0, atol=5e-9)
        np.testing.assert_allclose(earth.lla_from_ecef(r_e[k])[:2], back[k, :2], rtol=0, atol=1e-15)
        np.testing.assert_allclose(earth.lla_from_ecef(r_e[k])[2], back[k, 2], rtol=0, atol=2e-9)
        np.testing.assert_allclose(earth.C_en(*lla[k, :2]), C[k], rtol=0, atol=1e-15)
        np.testing.assert_allclose(earth.lla_from_ned(r_n[k], ref)[:2], from_ned[k, :2], rtol=0, atol=1e-15)
        np.testing.assert_allclose(earth.lla_from_ned(r_n[k], ref)[2], from_ned[k, 2], rtol=0, atol=2e-9)


def test_ecef_known_point():
    np.testing.assert_allclose(earth.ecef_from_lla([0.0, 0.0, 0.0]), [earth.A, 0, 0], atol=1e-9)
    np.testing.assert_allclose(earth.ecef_from_lla([np.pi / 2, 0.0, 0.0]), [0, 0, earth.B], atol=1e-6)


def test_ned_round_trip_and_axes():
    ref = np.array([np.radians(55.0), np.radians(37.0), 150.0])
    r_n = np.array([[1000.0, -200.0, -87.0], [0.0, 0.0, 0.0], [-30.0, 40.0, 5.0]])
    np.testing.assert_allclose(earth.ned_from_lla(earth.lla_from_ned(r_n, ref), ref), r_n, atol=1e-7)
    north = earth.lla_from_ned([10.0, 0.0, 0.0], ref)
    assert north[0] > ref[0] and north[1] == pytest.approx(ref[1], abs=1e-15)
    up = earth.lla_from_ned([0.0, 0.0, -10.0], ref)
    assert up[2] == pytest.approx(ref[2] + 10.0, abs=1e-6)


def test_curvilinear_difference_matches_ned_to_second_order():
    ref = np.array([np.radians(55.0), np.radians(37.0), 150.0])
    r_n = np.array([30.0, -20.0, 5.0])
    lla = earth.lla_from_ned(r_n, ref)
    # second-order terms: |r|^2 / R ~ 2e-4 m
    np.testing.assert_allclose(earth.curvilinear_ned_difference(lla, ref), r_n, atol=3e-4)


def test_rates():
    lat = np.radians(55.0)
    w = earth.omega_ie_n(lat)
    assert np.linalg.norm(w) == pytest.approx(earth.OMEGA_IE)
    R_N, R_E = earth.radii(lat)
    np.testing.assert_allclose(earth.omega_en_n(lat, 0.0, np.array([R_N, 0.0, 0.0]) * 1e-5),
                               [0.0, -1e-5, 0.0], atol=1e-18)
