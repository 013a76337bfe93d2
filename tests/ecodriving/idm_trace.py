"""Record SUMO's own IDM follower behind a scripted leader (helper of ``test_idm_vs_sumo.py``).

Run in a fresh process (libsumo holds one simulation per process): ``python idm_trace.py OUT.npz [av]``
(``av``: the follower has the AV vType's IDM parameters instead of the human driver's).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HUMAN = {"accel": 0.74, "decel": 1.67, "tau": 0.3, "minGap": 2.2, "length": 5.0}
AV = {"accel": 2.6, "decel": 4.5, "tau": 1.0, "minGap": 2.0, "length": 5.0}
SPEED_LIMIT = 15.0
STEP = 0.5


def leader_speed(t: float) -> float:
    """A leader that cruises, brakes to a stop, waits and drives off again (m/s)."""
    if t < 20:
        return 12.0
    if t < 30:
        return max(12.0 - 1.5 * (t - 20), 0.0)
    if t < 45:
        return 0.0
    if t < 70:
        return min(0.8 * (t - 45), 13.0)
    return 13.0 - 4.0 * np.sin((t - 70) / 6.0) ** 2


def main(out: str, follower: dict[str, float] = HUMAN) -> None:
    from mrmel_sb3.ecodriving.sumo_home import ensure_sumo_home, sumo_binary

    ensure_sumo_home()
    import libsumo

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "n.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="5000" y="0"/></nodes>')
        (d / "e.edg.xml").write_text(
            f'<edges><edge id="ab" from="a" to="b" numLanes="1" speed="{SPEED_LIMIT}"/></edges>'
        )
        subprocess.run(
            [
                sumo_binary("netconvert"),
                "-n",
                str(d / "n.nod.xml"),
                "-e",
                str(d / "e.edg.xml"),
                "-o",
                str(d / "net.xml"),
            ],
            check=True,
            capture_output=True,
        )
        attrs = " ".join(f'{k}="{v}"' for k, v in follower.items())
        (d / "r.rou.xml").write_text(
            f'<routes><vType id="human" carFollowModel="IDM" {attrs} speedDev="0"/>'
            '<vType id="lead" carFollowModel="IDM" accel="5" decel="9" speedDev="0"/>'
            '<route id="r" edges="ab"/>'
            '<vehicle id="L" type="lead" route="r" depart="0" departPos="60" departSpeed="12"/>'
            '<vehicle id="F" type="human" route="r" depart="0" departPos="0" departSpeed="10"/></routes>'
        )
        libsumo.start(
            ["sumo", "-n", str(d / "net.xml"), "-r", str(d / "r.rou.xml"), "--step-length", f"{STEP}", "--no-step-log"]
        )
        libsumo.simulationStep()
        libsumo.vehicle.setSpeedMode("L", 0)
        rows = []
        for k in range(240):
            t = k * STEP
            libsumo.vehicle.setSpeed("L", leader_speed(t))
            v = libsumo.vehicle.getSpeed("F")
            vl = libsumo.vehicle.getSpeed("L")
            gap = libsumo.vehicle.getPosition("L")[0] - follower["length"] - libsumo.vehicle.getPosition("F")[0]
            rows.append((t, v, vl, gap))
            libsumo.simulationStep()
        libsumo.close()
    np.savez(out, trace=np.array(rows))


if __name__ == "__main__":
    main(sys.argv[1], AV if sys.argv[2:] == ["av"] else HUMAN)
