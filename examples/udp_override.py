#!/usr/bin/env python3
"""Switch the override of `autograsp run|demo|collect --override udp:HOST:PORT`.

The datagram is the ASCII name of the mode: auto, open, close or hold
(case-insensitive, a trailing newline is fine, at most 16 bytes):

    python3 examples/udp_override.py --to 127.0.0.1:9871 close
"""

import argparse
import socket


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--to", default="127.0.0.1:9871", help="HOST:PORT autograsp listens on")
    p.add_argument("mode", choices=["auto", "open", "close", "hold"])
    a = p.parse_args()
    host, port = a.to.rsplit(":", 1)
    socket.socket(socket.AF_INET, socket.SOCK_DGRAM).sendto(a.mode.encode("ascii"), (host, int(port)))


if __name__ == "__main__":
    main()
