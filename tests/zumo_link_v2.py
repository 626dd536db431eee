"""A PC side of the Zumo link, version 2, written from robot_bridge_node/PROTOCOL.md alone
with Python's own hmac, hashlib and socket: it connects to a robot, checks its HELLO,
answers with AUTH, checks the telemetry under the session key, sends commands and reads
their acknowledgement back. Usage: zumo_link_v2.py PORT KEY_FILE. Prints one JSON line."""

import hashlib
import hmac
import json
import os
import socket
import struct
import sys
import time


def crc16_ccitt_false(data):
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def tag(key, data):
    return hmac.new(key, data, hashlib.sha256).digest()[:16]


def frame(kind, counter, payload, key, extra=b""):
    body = struct.pack("<BBHI", 2, kind, len(payload), counter) + payload
    body += tag(key, body + extra)
    return b"\x5a\x55" + body + struct.pack("<H", crc16_ccitt_false(body))


class Reader:
    def __init__(self, sock):
        self.sock, self.buf = sock, b""

    def next(self):
        """(kind, counter, payload, signed bytes, tag) of the next version 2 frame."""
        while True:
            if len(self.buf) >= 6 and self.buf[:2] == b"\x5a\x55":
                version, kind, n = struct.unpack("<BBH", self.buf[2:6])
                assert version == 2, f"version {version}"
                total = 6 + 4 + n + 16 + 2
                if len(self.buf) >= total:
                    f, self.buf = self.buf[:total], self.buf[total:]
                    assert struct.unpack("<H", f[-2:])[0] == crc16_ccitt_false(f[2:-2]), "checksum"
                    counter = struct.unpack("<I", f[6:10])[0]
                    return kind, counter, f[10 : 10 + n], f[2 : 10 + n], f[10 + n : 26 + n]
            chunk = self.sock.recv(4096)
            assert chunk, "the robot closed the connection"
            self.buf += chunk


def main():
    port, key = int(sys.argv[1]), bytes.fromhex(open(sys.argv[2]).read().strip())
    sock = socket.create_connection(("127.0.0.1", port))
    reader = Reader(sock)
    kind, counter, payload, signed, got = reader.next()
    assert (kind, counter, len(payload)) == (1, 0, 27), (kind, counter, len(payload))
    assert hmac.compare_digest(got, tag(key, signed)), "HELLO tag"
    robot_id, firmware, counts_x100, wheel_um = struct.unpack("<BHII", payload[:11])
    cr, cp = payload[11:], os.urandom(16)
    sock.sendall(frame(5, 0, cp, key, extra=cr))
    k_pr = hmac.new(key, b"zumo link v2 pc to robot" + cr + cp, hashlib.sha256).digest()
    k_rp = hmac.new(key, b"zumo link v2 robot to pc" + cr + cp, hashlib.sha256).digest()
    last, telemetry, sent = 0, [], 0
    deadline = time.time() + 1.5
    while time.time() < deadline:
        kind, counter, payload, signed, got = reader.next()
        assert kind == 2 and counter > last, (kind, counter, last)
        assert hmac.compare_digest(got, tag(k_rp, signed)), "TELEMETRY tag"
        last = counter
        seq, _, left, _, _, _, status, ack = struct.unpack("<IIiiHHBI", payload)
        telemetry.append((left, ack))
        if len(telemetry) % 4 == 0:
            sent += 1
            command = struct.pack("<IBhhH", 100 + sent, 0, 300, 300, 300)
            sock.sendall(frame(3, sent, command, k_pr))
    print(json.dumps({
        "robot_id": robot_id, "firmware": firmware, "counts_x100": counts_x100, "wheel_um": wheel_um,
        "telemetry": len(telemetry), "sent": sent, "last_ack": telemetry[-1][1], "moved_counts": telemetry[-1][0] - telemetry[0][0],
    }))


main()
