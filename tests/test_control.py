"""fal, the nonlinear gains, the controllers' validation and the saturation modes."""

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from par4.control import (
    ANPD,
    APD,
    CONTROLLERS,
    CTC,
    NANPD,
    LinearGains,
    ModelTerms,
    NonlinearGains,
    fal,
    fal_integral,
    make_controller,
    nonlinear_gain,
    saturate,
)
from par4.control import laws
from par4.errors import ConfigError

alphas = st.floats(0.05, 2.0)
deltas = st.floats(0.0, 0.5)
xs = st.floats(-3.0, 3.0)


@given(xs, alphas, deltas)
def test_fal_branches_and_gain_product(x, a, d):
    f = fal(x, a, d)
    assert np.isfinite(f)
    if abs(x) > d:
        assert f == pytest.approx(abs(x) ** a * np.sign(x), rel=1e-12)
    elif d > 0:
        assert f == pytest.approx(x * d ** (a - 1), rel=1e-12, abs=1e-300)
    # K(x) x = k fal(x)
    assert nonlinear_gain(x, 3.0, a, d) * x == pytest.approx(3.0 * f, rel=1e-12, abs=1e-300)
    # odd function
    assert fal(-x, a, d) == -f


@given(alphas, st.floats(1e-4, 0.5))
def test_fal_exact_at_the_boundary(a, d):
    # both branches give delta^alpha there; just outside agrees to first order
    assert fal(d, a, d) == pytest.approx(d**a, rel=1e-14)
    assert fal(d * (1 + 1e-12), a, d) == pytest.approx(d**a, rel=1e-10)


def test_fal_delta_zero_is_the_power_law_and_finite():
    x = np.array([-1e-300, -1e-17, 0.0, 1e-17, 0.2])
    f = fal(x, 0.1, 0.0)
    assert np.all(np.isfinite(f)) and f[2] == 0.0
    np.testing.assert_allclose(f, np.abs(x) ** 0.1 * np.sign(x))
    g = nonlinear_gain(x, 1e5, 0.1, 0.0)
    assert np.all(np.isfinite(g)) and g[2] == 0.0
    assert fal_integral(0.0, 0.1, 0.0) == 0.0


@given(st.floats(0.0, 1e6), st.sampled_from([0.1, 0.5, 0.75, 1.0, 1.5]))
def test_fal_power_is_libm_pow_or_the_correctly_rounded_square_root(x, a):
    p = laws.fal_power(x, a)
    if a == 0.5:
        assert p == math.sqrt(x)  # correctly rounded: within half an ulp of the exact root
        assert abs(p - x**0.5) <= math.ulp(x**0.5)  # and within an ulp of libm's pow
        assert laws.fal_power.py_func(x, a) == p
    else:
        assert p == x**a


def test_fal_is_linear_at_alpha_one():
    x = np.linspace(-2, 2, 41)
    np.testing.assert_allclose(fal(x, 1.0, 0.3), x)


def test_fal_vectorised_per_axis():
    e = np.array([1e-3, 0.0, -2e-4])
    a = np.array([0.1, 0.1, 0.1])
    d = np.array([9e-4, 0.0, 3e-4])
    f = fal(e, a, d)
    assert f.shape == (3,)
    np.testing.assert_allclose(f, [fal(e[i], a[i], d[i]) for i in range(3)])


@given(st.floats(-1.0, 1.0), alphas, deltas)
def test_fal_integral_derivative_is_fal(x, a, d):
    h = 1e-7
    if abs(abs(x) - d) < 2 * h or abs(x) < 2 * h:
        return
    fd = (fal_integral(x + h, a, d) - fal_integral(x - h, a, d)) / (2 * h)
    assert fd == pytest.approx(fal(x, a, d), rel=1e-5, abs=1e-6)
    assert fal_integral(x, a, d) >= 0


def _fal_before(x, a, d):
    # eq (20) as the laws computed it before the slopes were packed (Python's ** is libm's pow, as numba's)
    if abs(x) > d:
        return abs(x) ** a * (1.0 if x > 0 else -1.0)
    return x * d ** (a - 1.0) if d > 0 else 0.0


def _fal_integral_before(x, a, d):
    ax = abs(x)
    if ax > d:
        d1 = d ** (a + 1.0) if d > 0 else 0.0
        return 0.5 * d1 + (ax ** (a + 1.0) - d1) / (a + 1.0)
    return 0.5 * ax * ax * d ** (a - 1.0) if d > 0 else 0.0


@given(xs, alphas, deltas)
def test_fal_with_packed_slopes_is_fal_bit_for_bit(x, a, d):
    # the laws read fal's slope and Phi's corner from the packed gains: the same numbers as computing them
    slope, corner = laws.fal_slope(a, d), laws.fal_corner(a, d)
    assert laws.fal_sloped(x, a, d, slope) == _fal_before(x, a, d) == fal(x, a, d)
    assert laws.fal_integral_sloped(x, a, d, slope, corner) == _fal_integral_before(x, a, d)
    if d > 0:  # computed in numba and in Python (both libm's pow): equal
        assert slope == d ** (a - 1.0) and corner == d ** (a + 1.0)


@given(st.tuples(alphas, alphas, alphas), st.tuples(deltas, deltas, deltas))
def test_nonlinear_gains_pack_their_slopes_after_the_fields(a, d):
    g = NonlinearGains(alpha1=a, alpha2=a[::-1], delta1=d, delta2=d[::-1])
    p = g.packed()
    assert p.shape == (9, 3)
    np.testing.assert_array_equal(p[:6], [g.kp, g.kd, g.alpha1, g.alpha2, g.delta1, g.delta2])
    for i in range(3):
        assert p[6, i] == laws.fal_slope(a[i], d[i])
        assert p[7, i] == laws.fal_slope(a[2 - i], d[2 - i])
        assert p[8, i] == laws.fal_corner(a[i], d[i])
    assert LinearGains().packed().shape == (2, 3)  # no derived rows unless a gains class defines them

    @dataclass(frozen=True)
    class MoreGains(NonlinearGains):  # a subclass's field comes after the rows the built-in laws read
        kx: Any = 7.0

    np.testing.assert_array_equal(
        MoreGains(alpha1=a, delta1=d).packed(), np.vstack([NonlinearGains(alpha1=a, delta1=d).packed(), [7.0] * 3])
    )


def test_registry_and_defaults():
    # the built-ins, and whatever other tests registered (the example's controller) from outside par4
    builtin = {n for n, c in CONTROLLERS.items() if c.__module__.startswith("par4.")}
    assert builtin == {"apd", "anpd", "nanpd", "napd", "ctc", "pid", "adrc", "joint_pd", "joint_pid"}
    assert make_controller("APD") == APD()
    assert APD().gains.kp == (2e4,) * 3 and APD().gains.kd == (150.0,) * 3
    g = ANPD().gains
    assert g.kp == (1e5,) * 3 and g.kd == (5e3,) * 3 and g.alpha1 == (0.1,) * 3 and g.alpha2 == (0.5,) * 3
    lit = make_controller("nanpd", {"preset": "paper-literal"}).gains
    assert lit.delta1 == (9e-4, 0.0, 3e-4) and lit.delta2 == (416e-4, 0.0, 324e-4)
    assert NANPD().gains == ANPD().gains


@pytest.mark.parametrize(
    "call, pattern",
    [
        (lambda: make_controller("pidd"), r"controller 'pidd': unknown; choose one of apd, anpd, nanpd, napd, ctc, pid"),
        (lambda: make_controller("apd", {"kp": -1.0}), r"controllers.apd.kp = -1.0: expected values > 0"),
        (lambda: make_controller("apd", {"ki": 1.0}), r"controllers.apd.ki: unknown gain"),
        (lambda: make_controller("anpd", {"alpha1": 2.5}), r"controllers.anpd.alpha1 = 2.5: expected values <= 2"),
        (lambda: make_controller("anpd", {"alpha2": 0.0}), r"alpha2 = 0.0: expected values > 0"),
        (lambda: make_controller("anpd", {"delta1": [1e-3, -1e-3, 0]}), r"delta1 = .*expected values >= 0"),
        (lambda: make_controller("anpd", {"kd": [1, 2]}), r"kd = \[1, 2\]: expected a number or 3 numbers"),
        (lambda: make_controller("anpd", {"kp": float("nan")}), r"kp = nan: expected finite numbers"),
        (lambda: make_controller("apd", {"preset": "paper-literal"}), r"only preset is 'paper-literal'"),
        (lambda: LinearGains(kd=0.0), r"gains.kd = 0.0: expected values > 0"),
    ],
)
def test_bad_gains_are_refused(call, pattern):
    with pytest.raises(ConfigError, match=pattern):
        call()


def _terms():
    M = np.array([[3.0, 0.1, -0.2], [0.1, 3.2, 0.0], [-0.2, 0.0, 4.5]])
    C = np.array([[0.5, -0.1, 1.0], [0.2, 0.3, 0.0], [-1.0, 0.1, -0.4]])
    return ModelTerms(M, C)


def test_control_laws_are_the_equations():
    X, V = np.array([0.01, -0.02, -0.53]), np.array([0.3, 0.1, -0.2])
    ref = (np.array([0.012, -0.021, -0.531]), np.array([0.25, 0.12, -0.1]), np.array([5.0, -1.0, 2.0]))
    T = _terms()
    e, ed = ref[0] - X, ref[1] - V
    np.testing.assert_allclose(APD().force(0, X, V, ref, T), T.M @ ref[2] + T.C @ ref[1] + 2e4 * e + 150 * ed)
    g = ANPD().gains
    fb = 1e5 * fal(e, 0.1, g.delta1) + 5e3 * fal(ed, 0.5, g.delta2)
    np.testing.assert_allclose(ANPD().force(0, X, V, ref, T), T.M @ ref[2] + T.C @ ref[1] + fb)
    np.testing.assert_allclose(NANPD().force(0, X, V, ref, T), fb)
    np.testing.assert_allclose(make_controller("napd").force(0, X, V, ref, T), 2e4 * e + 150 * ed)
    np.testing.assert_allclose(CTC().force(0, X, V, ref, T), T.M @ (ref[2] + 200 * ed + 1e4 * e) + T.C @ V)


def test_saturation_modes():
    tau = np.array([120.0, -30.0, 45.0, -200.0])
    np.testing.assert_array_equal(saturate(tau, 90, "clip"), [90, -30, 45, -90])
    s = saturate(tau, 90, "scale")
    assert np.max(np.abs(s)) == pytest.approx(90)
    np.testing.assert_allclose(s / np.linalg.norm(s), tau / np.linalg.norm(tau))
    np.testing.assert_array_equal(saturate(tau, 90, "none"), tau)
    np.testing.assert_array_equal(saturate(tau / 10, 90, "scale"), tau / 10)
    with pytest.raises(ConfigError, match="saturation 'soft': unknown; choose one of clip, scale, none"):
        saturate(tau, 90, "soft")


def test_a_boolean_gain_and_a_controller_name_with_a_colon_are_refused():
    from dataclasses import dataclass
    from typing import ClassVar

    from par4.control import APD, register
    from par4.errors import ConfigError

    with pytest.raises(ConfigError, match=r"controllers.apd.kp = True: expected a number .* not a boolean"):
        make_controller("apd", {"kp": True})

    @dataclass(frozen=True)
    class Colon(APD):
        name: ClassVar[str] = "a:b"

    with pytest.raises(ConfigError, match=r"name 'a:b': expected a plain word"):
        register(Colon)


def test_derived_gain_rows_that_are_not_finite_are_named():
    from dataclasses import dataclass

    from par4.control import LinearGains
    from par4.errors import ConfigError

    @dataclass(frozen=True)
    class Derived(LinearGains):
        def derived(self):
            return [(float("nan"), 0.0, 0.0)]

    with pytest.raises(ConfigError, match=r"Derived.derived\(\): row 0 = \[nan, 0.0, 0.0\] is not finite"):
        Derived().packed()
    assert np.isfinite(make_controller("anpd", {"preset": "paper-literal"}).packed_gains()).all()


@settings(max_examples=400, deadline=None)
@given(
    st.floats(0.0, 3.0),
    st.one_of(st.just(0.0), st.floats(1e-12, 50.0), st.floats(0.0, 1e300), st.floats(0.0, 1e-300)),
)
def test_the_gains_slopes_from_python_are_the_compiled_laws_bits(alpha, delta):
    """NonlinearGains.derived() runs fal_slope and fal_corner as Python: the same bits as compiled (libm's pow)."""
    from par4.control.controllers import _as_compiled

    for f in (laws.fal_slope, laws.fal_corner):
        assert _as_compiled(f)(alpha, delta).hex() == f(alpha, delta).hex()


def test_gains_whose_slopes_overflow_are_refused_by_name():
    with pytest.raises(ConfigError, match="not finite"):
        NonlinearGains(alpha1=(2.0, 2.0, 2.0), delta1=(1e200, 0.01, 0.01)).packed()
