"""The uncertain model G(Delta): structure, grid, sampling, model files."""

import json

import numpy as np
import pytest

from afm.errors import ModelFileError
from afm.model import actuator_model, load_actuator, model_grid, sample_box


def test_grid_is_the_papers_90_models(grid):
    assert len(grid) == 90
    assert sorted(set(grid.fundamental_hz)) == [1500.0, 2200.0, 5950.0]
    assert np.allclose(sorted(set(grid.static_gain_m_per_v)), np.linspace(12.4e-9, 32.4e-9, 6))
    assert np.allclose(sorted(set(grid.delay_s)), np.linspace(0.05e-3, 0.25e-3, 5))
    assert grid[89].label() == "actuator 3, 32.4 nm/V, 0.25 ms"
    assert all(m.n_states == 7 for m in grid)


def test_static_gain_is_the_parameter_for_every_model(grid):
    for m in grid:
        dc = -(m.C @ np.linalg.solve(m.A, m.B))[0, 0]
        assert dc == pytest.approx(m.static_gain_m_per_v, rel=1e-12)


def test_modes_have_the_files_frequencies_and_damping(actuator):
    m = actuator_model(actuator, 5950.0, 20e-9, 0.1e-3)
    poles = np.linalg.eigvals(m.A)
    osc = poles[np.abs(poles.imag) > 0]
    wn = np.sort(np.unique(np.round(np.abs(osc), 6)))
    want = [2 * np.pi * 5950.0 * md.frequency_ratio for md in actuator.modes]
    assert np.allclose(wn, want, rtol=1e-9)
    zeta = sorted(set(np.round(-osc.real / np.abs(osc), 9)))
    assert np.allclose(sorted(zeta), sorted(md.damping_ratio for md in actuator.modes), rtol=1e-6)
    assert np.min(np.abs(poles + 2 / 0.1e-3)) < 1e-6  # the Pade pole at -2/Tr


def test_uncertainties_enter_the_matrices_the_paper_names(actuator):
    base = actuator_model(actuator, 2200.0, 20e-9, 0.1e-3)
    f = actuator_model(actuator, 5950.0, 20e-9, 0.1e-3)
    k = actuator_model(actuator, 2200.0, 30e-9, 0.1e-3)
    d = actuator_model(actuator, 2200.0, 20e-9, 0.2e-3)

    def changed(other):
        return {n for n in "ABC" if not np.array_equal(getattr(base, n), getattr(other, n))}

    assert changed(f) == {"A"}  # Delta(1) only in A
    assert changed(k) == {"B"}  # Delta(2) only in B
    assert changed(d) == {"A", "C"}  # Delta(3) only in A and C


def test_transfer_function_is_modes_times_the_pade_of_equation_3(actuator):
    f1, k, tr = 5950.0, 12.4e-9, 0.25e-3
    m = actuator_model(actuator, f1, k, tr)
    s = 1j * np.array([100.0, 3000.0, 37000.0, 2e5])
    want = (
        sum(
            md.participation
            * k
            * (2 * np.pi * f1 * md.frequency_ratio) ** 2
            / (
                s**2
                + 2 * md.damping_ratio * (2 * np.pi * f1 * md.frequency_ratio) * s
                + (2 * np.pi * f1 * md.frequency_ratio) ** 2
            )
            for md in actuator.modes
        )
        * (1 - tr * s / 2)
        / (1 + tr * s / 2)
    )
    got = np.array([complex(m.ss()(x)) for x in s])
    assert np.allclose(got, want, rtol=1e-9)


def test_monte_carlo_sampling_is_seeded_and_inside_the_box(actuator):
    a = sample_box(actuator, 200, seed=7)
    b = sample_box(actuator, 200, seed=7)
    c = sample_box(actuator, 200, seed=8)
    assert np.array_equal(a.A, b.A) and np.array_equal(a.B, b.B)
    assert not np.array_equal(a.A, c.A)
    assert a.fundamental_hz.min() >= 1500 and a.fundamental_hz.max() <= 5950
    assert a.static_gain_m_per_v.min() >= 12.4e-9 and a.static_gain_m_per_v.max() <= 32.4e-9
    assert a.delay_s.min() >= 0.05e-3 and a.delay_s.max() <= 0.25e-3
    wide = sample_box(actuator, 500, seed=7, widen=0.2)
    assert wide.static_gain_m_per_v.max() > 32.4e-9 and wide.static_gain_m_per_v.min() < 12.4e-9


def _write(tmp_path, data):
    p = tmp_path / "act.json"
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def _bundled():
    from afm.model import default_actuator_path

    return json.loads(default_actuator_path().read_text())


def test_a_user_model_file_is_loaded(tmp_path):
    data = _bundled()
    data["actuators"] = [{"name": "my stage", "fundamental_hz": 4000.0}]
    data["nominal"]["actuator"] = 1
    data["static_gain_m_per_v"]["count"] = 3
    act = load_actuator(_write(tmp_path, data))
    assert len(model_grid(act)) == 1 * 3 * 5


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["modes"][1].update(participation=0.5), "participations must sum to 1"),
        (lambda d: d["modes"][2].update(frequency_ratio=2.0), "strictly increasing"),
        (lambda d: d["nominal"].update(actuator=9), "nominal.actuator"),
        (lambda d: d["delay_s"].update(max=0.25), "is it in ms"),
        (lambda d: d["static_gain_m_per_v"].update(min=40e-9), "min < max"),
        (lambda d: d["modes"][0].update(damping_ratio=-0.1), "modes.0.damping_ratio"),
        (lambda d: d.update(format="afm-actuator/9"), "format must be"),
        (lambda d: d.pop("limits"), "limits"),
        (lambda d: d["actuators"][0].update(fundamental_hz="fast"), "actuators.0.fundamental_hz"),
        (lambda d: d["delay_s"].update(count=True), "delay_s.count: an integer is expected, not true or false"),
        # 3 x 100 x 5 = 1500 models, every one analysed for each candidate of a design
        (lambda d: d["static_gain_m_per_v"].update(count=100), r"the grid would hold 1500 models .*at most 1000"),
    ],
)
def test_inconsistent_model_files_are_refused_with_the_field_named(tmp_path, mutate, message):
    data = _bundled()
    mutate(data)
    with pytest.raises(ModelFileError, match=message):
        load_actuator(_write(tmp_path, data))


def test_unreadable_model_files_are_refused(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        load_actuator(tmp_path / "missing.json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_actuator(_write(tmp_path, "{not json"))
    with pytest.raises(ModelFileError, match="must be a JSON object"):
        load_actuator(_write(tmp_path, "[1, 2]"))
