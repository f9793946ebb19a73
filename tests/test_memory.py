"""Device memory estimate (issue 7): within 2x of what is allocated; a scene too large stops before any work."""
import os

import numpy as np
import pytest
import warp as wp

import warpfdem as wf
from warpfdem import cli, lab, memory, mesh
from warpfdem.errors import ConfigError, DeviceMemoryError

MORTAR = dict(density=2200.0, youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6, cohesion=22e6,
              internal_friction_deg=35.0, fracture_friction_deg=30.0, mode1_energy=30.0, mode2_energy=150.0,
              damping=0.1)


def ucs_data(device="cpu", precision="float32", element_size=0.0025):
    return {"test": dict(kind="ucs", width=0.02, height=0.04),
            "mesh": dict(element_size=element_size, seed=1), "material": dict(MORTAR),
            "solver": dict(device=device, precision=precision),
            "output": dict(pictures=False, progress=False, snapshots=0)}


def allocated_bytes(*objects) -> int:
    """Bytes of every Warp array held by the objects (views, named _*, left out), plus the hash grid's."""
    total, seen = 0, set()
    for o in objects:
        for name, v in vars(o).items():
            if isinstance(v, wp.array) and not name.startswith("_") and id(v) not in seen:
                seen.add(id(v))
                total += v.capacity
    return total


def _mixed_builder():
    """A breakable body, an unbreakable (continuous) one and a rigid one, with loads."""
    b = wf.ModelBuilder()
    m = b.add_material(wf.Material(**MORTAR))
    b.add_body(mesh.rectangle(0.02, 0.02, 0.003, seed=1), m)
    b.add_body(mesh.structured_rectangle(0.02, 0.01, 6, 3, origin=(0.0, 0.021)), m, breakable=False)
    b.add_body(mesh.structured_rectangle(0.03, 0.004, 8, 1, origin=(-0.005, -0.005)), m, rigid=True,
               velocity=(0.0, 0.1))
    b.add_edge_pressure(lambda X: X[:, 1] > 0.0305, 1e6, body=1)
    return b


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("contact", [True, False, "deterministic"])
def test_estimate_within_2x_of_allocated(device, precision, contact):
    deterministic = contact == "deterministic"
    for model in (lab.build_specimen(lab.validate_config(ucs_data(device, precision))).model,
                  _mixed_builder().finalize(device, precision)):
        sol = wf.Solver(model, contact=bool(contact), deterministic=deterministic)
        st = model.state()
        sol.run(st, 10, interval=10)  # allocates the solver's buffers, detects the couples
        objs = [model, st, sol.control, sol] + ([sol.contact, sol.contact.bp] if contact else [])
        real = allocated_bytes(*objs)
        if contact:
            grid_dim = int(min(1024, max(4, np.ceil(np.sqrt(model.n_triangles)))))
            real += 2 * grid_dim ** 2 * 4 + 2 * 2 * (3 * model.n_triangles // 2) * 4  # hash grid (native)
        modes = dict(contact=bool(contact), deterministic=deterministic,
                     sort_couples=bool(contact) and sol.contact.sort_couples)
        est = memory.estimate(model.layout, precision, **modes)
        assert est == memory.estimate(model.layout.counts, precision, **modes)
        assert 0.5 * real <= est <= 2.0 * real, f"estimate {est} vs allocated {real} ({model})"
        # the interval temporaries are the only part not held: the rest is close
        held = est - memory.breakdown(model.layout, precision, **modes)["temporaries"]
        assert 0.9 * real <= held <= 1.1 * real, f"held estimate {held} vs allocated {real}"


def test_small_limit_stops_finalize_naming_estimate_and_limit():
    b = _mixed_builder()
    need = memory.estimate(b.finalize("cpu", "float32").layout, "float32")
    with pytest.raises(DeviceMemoryError) as err:
        b.finalize("cpu", "float32", memory_limit=need - 1)
    msg = str(err.value)
    assert f"({need} bytes) on cpu" in msg and f"({need - 1} bytes) allowed" in msg and "scene needs ~" in msg
    b.finalize("cpu", "float32", memory_limit=need)  # exactly enough
    # without contact the scene needs less
    assert memory.estimate(b.finalize("cpu").layout, "float64", contact=False) < memory.estimate(
        b.finalize("cpu").layout, "float64", contact=True)


def test_scene_too_large_for_the_device_is_refused_before_allocation(device, monkeypatch):
    # counts of a scene far beyond any device's memory: the real available memory is the limit
    monkeypatch.delenv(memory.ENV_LIMIT, raising=False)
    huge = memory.Counts(n_nodes=3 * 10 ** 10, n_triangles=10 ** 10, n_split=10 ** 10, n_joints=15 * 10 ** 9)
    with pytest.raises(DeviceMemoryError, match=rf"GiB \(\d+ bytes\) on {device}, .* GiB \(\d+ bytes\) available"):
        memory.check(huge, wp.get_device(device), "float32")
    assert memory.check(memory.Counts(n_nodes=30, n_triangles=10, n_split=10, n_joints=15), wp.get_device(device)) > 0


def test_environment_limit_stops_the_cli_before_any_work(tmp_path, monkeypatch, capsys):
    path = tmp_path / "ucs.toml"
    path.write_text('[test]\nkind = "ucs"\nwidth = 0.02\nheight = 0.04\n[mesh]\nelement_size = 0.0025\n'
                    '[solver]\ndevice = "cpu"\n[output]\npictures = false\nprogress = false\n')
    monkeypatch.setenv(memory.ENV_LIMIT, "64KiB")
    assert cli.main(["run", str(path), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "scene needs ~" in err and f"65536 bytes) allowed ({memory.ENV_LIMIT})" in err
    assert not os.path.exists(tmp_path / "run" / "run.h5")
    monkeypatch.setenv(memory.ENV_LIMIT, "lots")
    with pytest.raises(ConfigError, match=memory.ENV_LIMIT):
        lab.build_specimen(lab.load_config(str(path)))


def test_parse_bytes():
    assert memory.parse_bytes("123") == 123
    assert memory.parse_bytes("2 KiB") == 2048
    assert memory.parse_bytes("1.5GB") == 1_500_000_000
    assert memory.parse_bytes(4096) == 4096
    with pytest.raises(ConfigError):
        memory.parse_bytes("12 parsecs")
