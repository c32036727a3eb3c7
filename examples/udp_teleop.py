#!/usr/bin/env python3
"""Send joint targets to `autograsp collect --teleop udp:HOST:PORT`.

The datagram is 24 bytes: six little-endian IEEE-754 float32 joint targets
in degrees, in the Ability Hand's order: index, middle, ring, pinky,
thumb flexor, thumb rotator (fingers and thumb flexor 0..100, rotator
-100..0; autograsp clamps and rate-limits whatever it gets). Anything else
(another length, a NaN) is counted and ignored by autograsp.

A retargeting sidecar produces these targets from a tracked human hand; one
way is dex-retargeting (https://github.com/dexsuite/dex-retargeting) with its
Ability Hand configuration (`ability_hand_right.yml` / `ability_hand_left.yml`
under `configs/teleop/`): map its qpos (radians, in the URDF's joint order)
to the six actuated joints above, in degrees, and send them with `send()`.

Without a tracker, this script plays a slow grasp-and-release cycle:

    python3 examples/udp_teleop.py --to 127.0.0.1:9870 --hz 30
"""

import argparse
import math
import socket
import struct
import time


def send(sock, addr, targets):
    """One datagram: six float32, little-endian, degrees."""
    if len(targets) != 6:
        raise ValueError("six joint targets expected")
    sock.sendto(struct.pack("<6f", *targets), addr)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--to", default="127.0.0.1:9870", help="HOST:PORT autograsp listens on")
    p.add_argument("--hz", type=float, default=30.0, help="datagrams per second")
    p.add_argument("--period", type=float, default=6.0, help="seconds per grasp cycle")
    a = p.parse_args()
    host, port = a.to.rsplit(":", 1)
    addr = (host, int(port))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    while True:
        t = time.monotonic() - t0
        c = 0.5 - 0.5 * math.cos(2 * math.pi * t / a.period)  # 0 open .. 1 closed
        send(sock, addr, [75 * c, 75 * c, 75 * c, 75 * c, 65 * c, -60 * c])
        time.sleep(1.0 / a.hz)


if __name__ == "__main__":
    main()
