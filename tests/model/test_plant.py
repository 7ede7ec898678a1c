"""Plant generation: seeded deviations that respect the datum, sensors, plant files."""
import numpy as np
import pytest
import yaml

from crosshead_model import GeometryError, datum_indices, load_robot
from crosshead_model.plant import generate_plant, load_plant, perfect_plant


def test_deviations_respect_the_datum_and_have_the_asked_size():
    nominal = load_robot()
    devs = []
    for seed in range(30):
        plant = generate_plant(nominal, seed=seed)
        dev = plant.model.geometry.to_vector() - nominal.geometry.to_vector()
        assert np.all(dev[datum_indices()] == 0.0)
        devs.append(dev)
    devs = np.array(devs)
    free = np.setdiff1d(np.arange(24), datum_indices())
    assert np.std(devs[:, free]) == pytest.approx(3e-4, rel=0.15)
    assert np.std(devs[:, 24:]) == pytest.approx(1e-3, rel=0.25)


def test_seed_reproduces_and_other_seeds_differ():
    a, b, c = generate_plant(seed=5), generate_plant(seed=5), generate_plant(seed=6)
    np.testing.assert_array_equal(a.model.geometry.to_vector(), b.model.geometry.to_vector())
    assert np.any(a.model.geometry.to_vector() != c.model.geometry.to_vector())


def test_encoder_readings_are_quantized_offset_and_eccentric():
    plant = generate_plant(seed=2, eccentricity=2e-4)
    res = plant.model.encoder_resolution
    arm = np.array([0.1, 1.6, -3.1, -1.5])
    r = plant.encoder_readings(arm)
    np.testing.assert_allclose(r / res, np.round(r / res), atol=1e-6)
    expected = arm + plant.model.geometry.encoder_offset + 2e-4 * np.sin(arm + plant.eccentricity_phase)
    assert np.max(np.abs(r - expected)) <= res / 2 + 1e-15
    ideal = perfect_plant().encoder_readings(arm)
    np.testing.assert_array_equal(ideal, arm)


def test_noise_has_the_asked_sigma():
    plant = generate_plant(seed=1, noise_sigma=1e-4, quantize=False)
    rng = np.random.default_rng(0)
    arm = np.zeros(4)
    samples = np.array([plant.encoder_readings(arm, rng) for _ in range(4000)]) - plant.model.geometry.encoder_offset
    assert np.std(samples) == pytest.approx(1e-4, rel=0.05)


def test_default_plant_file_loads():
    plant = load_plant()
    assert plant.seed == 1 and plant.quantize and plant.velocity_source == "true"
    assert np.any(plant.model.geometry.to_vector() != plant.nominal.geometry.to_vector())


@pytest.mark.parametrize("data, message", [
    ({"seed": 1, "colour": 2}, "unknown key plant.colour"),
    ({"deviations": {"sigma": 1}}, "unknown key plant.deviations.sigma"),
    ({"faults": [{"drive": 5, "time": 1.0}]}, "plant.faults\\[0\\].drive must be 1..4"),
    ({"faults": [{"drive": 1}]}, "plant.faults\\[0\\] must be"),
    ({"velocity_source": "guess"}, "velocity_source must be one of"),
    ({"deviations": {"geometry_sigma": -1}}, "geometry_sigma must be >= 0"),
])
def test_bad_plant_file_names_the_field(tmp_path, data, message):
    path = tmp_path / "plant.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(GeometryError, match=message):
        load_plant(path)


def test_plant_file_with_relative_nominal(tmp_path):
    from crosshead_model import save_robot
    save_robot(load_robot(), tmp_path / "robot.yaml")
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump({"nominal": "robot.yaml", "seed": 4,
                                                         "faults": [{"drive": 2, "time": 0.5}]}))
    plant = load_plant(tmp_path / "plant.yaml")
    assert plant.faults[0].drive == 1 and plant.faults[0].time == 0.5
