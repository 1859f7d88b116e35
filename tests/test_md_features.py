"""The MD engine compiles in only the features its scene uses (docs/architecture.md,
"Features a run does not use"): the dashpot when it starts with damping > 0, the kicks
of walls 1 and 2 (of the cell lengths) when a wall starts mobile.

An engine without a feature has no code for it: a value written straight into the
field that the feature would read changes nothing. An engine without a feature refuses
to be given it. And where a run does not use a feature, the kernels without it give the
bits of the kernels with it.
"""

import hashlib

import numpy as np
import pytest

from granular.errors import InputError
from granular.kernels.md import MDEngine


def gas(n: int = 40, seed: int = 6):
    """Discs in an 8 x 7 box with overlaps and wall contacts, random velocities."""
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.25, 0.5, n)
    box = np.array([8.0, 7.0])
    pos = rng.uniform([0.6, 0.6], box - 0.6, (n, 2))
    return radii, pos, box, rng.normal(0.0, 1.0, (n, 2))


def digest(eng: MDEngine) -> str:
    s = eng.state()
    h = hashlib.sha256()
    for a in (s.positions, s.velocities, s.lengths, s.wall_velocities, *eng.forces()):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def test_the_features_follow_the_scene_and_are_part_of_the_kernel_key():
    radii, pos, box, _ = gas()
    cases = [({"damping": 0.0, "walls_mobile": False}, (False, False)),
             ({"damping": 0.3, "walls_mobile": False}, (True, False)),
             ({"damping": 0.0, "walls_mobile": (True, False)}, (False, True)),
             ({"damping": 0.3}, (True, True)),   # walls mobile by default
             ({"damping": 0.0, "walls_mobile": False, "dashpot": True, "wall_kicks": True},
              (True, True))]
    for kwargs, (dashpot, kicks) in cases:
        eng = MDEngine(radii, pos, box, k_n=1e3, **kwargs)
        assert eng.features == {"dashpot": dashpot, "wall_kicks": kicks}, kwargs
        assert eng._holder._key[-2:] == (dashpot, kicks)


def test_an_engine_without_a_feature_refuses_it_and_says_how_to_build_one():
    radii, pos, box, _ = gas()
    eng = MDEngine(radii, pos, box, k_n=1e3, walls_mobile=False)
    with pytest.raises(InputError, match="dashpot=True"):
        eng.set_damping(0.3)
    with pytest.raises(InputError, match="wall_kicks=True"):
        eng.set_walls_mobile(True)
    with pytest.raises(InputError, match="wall_kicks=True"):
        eng.set_walls_mobile((False, True))
    eng.set_damping(0.0)            # what it has: accepted
    eng.set_walls_mobile(False)
    assert eng.damping == 0.0 and eng.mobile_walls == (False, False)
    with pytest.raises(InputError, match="dashpot=False"):
        MDEngine(radii, pos, box, damping=0.3, dashpot=False)
    with pytest.raises(InputError, match="wall_kicks=False"):
        MDEngine(radii, pos, box, walls_mobile=(False, True), wall_kicks=False)
    with pytest.raises(InputError, match="dashpot must be"):
        MDEngine(radii, pos, box, dashpot="yes")


def test_a_held_wall_of_an_engine_without_kicks_can_still_be_driven():
    """Strain control drives a held wall kinematically (L += dt V): no kick is needed."""
    radii, pos, box, _ = gas()
    eng = MDEngine(radii, pos, box, k_n=1e3, walls_mobile=False)
    eng.set_wall_velocity(2, -0.5)
    eng.run(100)
    st = eng.state()
    assert st.lengths[1] == pytest.approx(box[1] - 0.5 * 100 * eng.dt, rel=1e-12)
    assert st.lengths[0] == box[0] and st.wall_velocities[1] == -0.5


@pytest.mark.parametrize("threads", [1, 2])
def test_compiled_out_features_are_not_in_the_kernels(threads):
    """A damping ratio and mobile walls written straight into the fields (past the
    checks of set_damping and set_walls_mobile) change nothing in an engine built
    without the dashpot and the kicks; in one built with them they damp the gas and
    set the walls moving."""
    radii, pos, box, vel = gas()
    runs = {}
    for label, kw in {"without": {}, "with": {"dashpot": True, "wall_kicks": True}}.items():
        for poke in (False, True):
            eng = MDEngine(radii, pos, box, k_n=1e3, walls_mobile=False,
                           forces=(40.0, 40.0), threads=threads, **kw)
            eng.set_state(velocities=vel)
            if poke:
                eng.zeta[None] = 0.5
                eng.mobile[None] = 3
            eng.run(300)
            runs[label, poke] = (digest(eng), eng.energies()["kinetic"], eng.state())
    assert runs["without", True][0] == runs["without", False][0]
    held = runs["without", True][2]
    assert np.array_equal(held.lengths, box) and not np.any(held.wall_velocities)
    assert runs["with", False][0] == runs["without", False][0]
    damped = runs["with", True]
    assert damped[1] < 0.5 * runs["with", False][1]   # the dashpot took energy out
    assert np.all(damped[2].lengths != box) and np.all(damped[2].wall_velocities != 0)


SCENES = {   # engine options, then what the run does (MD, a drive, FIRE)
    "box, 1 thread": {"threads": 1},
    "box, team": {"threads": 2},
    "box, parallel path": {"serial": False},
    "periodic": {"threads": 1, "boundary": "periodic"},
}


@pytest.mark.parametrize("scene", list(SCENES))
def test_kernels_without_the_features_give_the_bits_of_the_full_ones(scene):
    """Damping 0 and walls held: the engine without the dashpot and the kicks runs MD
    (with a driven wall in the box), then FIRE, to the same bits as one with them."""
    radii, pos, box, vel = gas(n=40, seed=9)
    kw = SCENES[scene]
    if kw.get("boundary") == "periodic":
        pos = np.mod(pos, box)
    out = []
    for full in (False, True):
        eng = MDEngine(radii, pos, box, k_n=1e3, walls_mobile=False, dashpot=full,
                       wall_kicks=full, **kw)
        assert eng.features == {"dashpot": full, "wall_kicks": full}
        eng.set_state(velocities=vel)
        eng.run(400)
        if kw.get("boundary") != "periodic":
            eng.set_wall_velocity(1, -0.2)
            eng.run(200)
            eng.set_wall_velocity(1, 0.0)
        eng.fire(1e-6, max_steps=500)
        out.append((digest(eng), eng.steps_done, eng.rebuilds))
    assert out[0] == out[1]
    assert out[0][2] > 2   # lists were rebuilt along the way
