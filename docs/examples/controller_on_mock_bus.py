"""Two instruments' controllers on the simulated drives, over an in-process CAN bus.

    python docs/examples/controller_on_mock_bus.py [SECONDS]

The station (every controller, the instrument-to-drive map, enable / hold / trip) is the
one `endoservo sim` and `endoservo run` drive; here its feedback is the encoders alone (no
camera), its targets a circle around each start tip, the loop lockstep on the bus's SYNC.
"""

import sys

import numpy as np

from drivers.sim.rig import InProcessRig
from drivers.teleop import ScriptedTeleop, make_scripts
from servo.app.sim import start_homes, start_pose
from servo.config import load_config
from servo.station import Station


def main(seconds: float = 2.0) -> None:
    config = load_config()  # configs/sim.toml
    station = Station(config, feedback=False)
    q0 = {n: start_pose(m) for n, m in zip(station.names, station.models, strict=True)}
    teleop = ScriptedTeleop(make_scripts("circle", start_homes(config)), config.period_s)
    with InProcessRig(list(config.drives), config.can, config.sim, initial_q=q0) as rig:
        fb = rig.group.start()  # NMT, PDO mapping by SDO, CiA 402 to OPERATION ENABLED
        station.start(fb)
        errors = {n: [] for n in station.names}
        for k in range(int(round(seconds / config.period_s))):
            t = k * config.period_s
            samples = teleop.poll(t)
            cycle = station.step(t, samples, fb)
            fb = rig.group.cycle(cycle.setpoints)  # RPDOs, SYNC, the drives' TPDOs
            station.on_feedback(t, fb)
            for n, m, q in zip(station.names, station.models, station.motors(fb), strict=True):
                if n in samples:
                    errors[n].append(np.linalg.norm(m.tip(q) - samples[n].tip_mm))
    for n, e in errors.items():
        print(f"{n}: {station.states[n].value}, model tip vs target: median "
              f"{np.median(e):.3f} mm over {len(e)} cycles")


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 2.0)
