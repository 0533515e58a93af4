import dataclasses

import pytest

from drivers.sim.rig import InProcessRig


@pytest.fixture
def rig(config):
    with InProcessRig(list(config.drives), config.can, config.sim) as r:
        yield r


@pytest.fixture
def make_rig(config):
    """A rig with changed CAN or sim settings: make_rig(can=..., sim=..., specs=...)."""
    rigs = []

    def make(specs=None, can=None, sim=None, sim_specs=None, client_can=None, **sim_changes):
        sim = sim or dataclasses.replace(config.sim, **sim_changes)
        r = InProcessRig(list(specs or config.drives), can or config.can, sim,
                         sim_specs=sim_specs, client_can=client_can)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()
