//! The Zumo link protocol (`robot_bridge_node/PROTOCOL.md`): framing, checksums and
//! payloads of both versions, with a streaming decoder that resynchronizes after bad input
//! and counts every frame it drops. Version 2's authentication (keys, handshake, tags,
//! counters) is [`super::link`]'s; this module only carries its counter and tag.

/// First two bytes of every frame.
pub const MAGIC: [u8; 2] = [0x5A, 0x55];
/// Unauthenticated frames.
pub const VERSION_1: u8 = 1;
/// Frames with a counter and an HMAC tag.
pub const VERSION_2: u8 = 2;
/// Largest payload [bytes].
pub const MAX_PAYLOAD: usize = 48;
/// Magic, version, kind, length.
const HEADER: usize = 6;
/// Version 2: the frame counter after the header [bytes].
const COUNTER: usize = 4;
/// Version 2: the truncated HMAC-SHA256 after the payload [bytes].
pub const TAG: usize = 16;
/// Version 2: the robot's challenge in HELLO, the PC's in AUTH [bytes].
pub const NONCE: usize = 16;
const CHECKSUM: usize = 2;
/// Largest frame [bytes].
pub const MAX_FRAME: usize = HEADER + COUNTER + MAX_PAYLOAD + TAG + CHECKSUM;

const CRC: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740);

/// Status bits of a telemetry frame.
pub mod status {
    /// Motors stopped by the watchdog.
    pub const WATCHDOG_STOPPED: u8 = 0x01;
    /// Battery below 4.0 V.
    pub const LOW_BATTERY: u8 = 0x02;
    /// The last command was out of range and refused.
    pub const COMMAND_REFUSED: u8 = 0x04;
}

/// Sent once by a robot on connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hello {
    pub robot_id: u8,
    pub firmware_version: u16,
    /// Encoder counts per wheel revolution x 100.
    pub counts_per_rev_x100: u32,
    /// [um]
    pub wheel_diameter_um: u32,
    /// Version 2: the robot's fresh random challenge (zeros and not sent in version 1).
    pub challenge: [u8; NONCE],
}

/// What a robot reports every telemetry period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Telemetry {
    pub seq: u32,
    /// [ms] since power-up.
    pub time_ms: u32,
    /// Cumulative encoder counts [counts].
    pub left_counts: i32,
    pub right_counts: i32,
    /// Distance to the robot ahead [mm]; 0 when nothing is in range.
    pub ir_distance_mm: u16,
    /// [mV]
    pub battery_mv: u16,
    /// [`status`] bits.
    pub status: u8,
    /// Sequence number of the last command applied.
    pub ack_seq: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotorMode {
    /// Values are PWM duties in 1/400 of full scale (-400..=400).
    Duty = 0,
    /// Values are wheel speeds in 0.1 RPM, held by the firmware's speed loop.
    Rpm = 1,
}

/// The motor command for both sides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Command {
    pub seq: u32,
    pub mode: MotorMode,
    pub left: i16,
    pub right: i16,
    /// [ms] Range [50, 5000].
    pub watchdog_ms: u16,
}

/// Largest duty magnitude (Zumo `setSpeeds` units).
pub const MAX_DUTY: i16 = 400;
/// Watchdog range [ms].
pub const WATCHDOG_RANGE_MS: std::ops::RangeInclusive<u16> = 50..=5000;

impl Command {
    /// Whether a robot accepts it: duties within +-400, watchdog within its range.
    pub fn in_range(&self) -> bool {
        let values_ok = match self.mode {
            MotorMode::Duty => self.left.abs() <= MAX_DUTY && self.right.abs() <= MAX_DUTY,
            MotorMode::Rpm => true,
        };
        values_ok && WATCHDOG_RANGE_MS.contains(&self.watchdog_ms)
    }
}

/// One decoded frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    Hello(Hello),
    Telemetry(Telemetry),
    Command(Command),
    Heartbeat {
        seq: u32,
    },
    /// Version 2, PC to robot: the answer to HELLO's challenge, with the PC's own.
    Auth {
        challenge: [u8; NONCE],
    },
}

const HELLO: u8 = 1;
const TELEMETRY: u8 = 2;
const COMMAND: u8 = 3;
const HEARTBEAT: u8 = 4;
const AUTH: u8 = 5;

/// Payload size of each kind of a version [bytes].
fn payload_len(version: u8, kind: u8) -> Option<usize> {
    Some(match (version, kind) {
        (VERSION_1, HELLO) => 11,
        (VERSION_2, HELLO) => 11 + NONCE,
        (_, TELEMETRY) => 25,
        (_, COMMAND) => 11,
        (_, HEARTBEAT) => 4,
        (VERSION_2, AUTH) => NONCE,
        _ => return None,
    })
}

/// The counter and tag of a version 2 frame, and the bytes the tag covers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Seal {
    pub counter: u32,
    pub tag: [u8; TAG],
    /// Version, kind, length, counter and payload.
    pub signed: Vec<u8>,
}

/// One well-formed frame as received: version 1 frames carry no seal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Packet {
    pub frame: Frame,
    pub seal: Option<Seal>,
}

impl Frame {
    /// The frame in version 1, unauthenticated.
    pub fn encode_v1(&self) -> Vec<u8> {
        let (kind, p) = self.payload(VERSION_1);
        let mut out = Vec::with_capacity(HEADER + p.len() + CHECKSUM);
        out.extend(MAGIC);
        out.push(VERSION_1);
        out.push(kind);
        out.extend((p.len() as u16).to_le_bytes());
        out.extend(&p);
        let crc = CRC.checksum(&out[2..]);
        out.extend(crc.to_le_bytes());
        out
    }

    /// The frame in version 2 with `counter`, tagged by `mac` over version, kind, length,
    /// counter and payload.
    pub fn encode_v2(&self, counter: u32, mac: impl FnOnce(&[u8]) -> [u8; TAG]) -> Vec<u8> {
        let (kind, p) = self.payload(VERSION_2);
        let mut out = Vec::with_capacity(MAX_FRAME);
        out.extend(MAGIC);
        out.push(VERSION_2);
        out.push(kind);
        out.extend((p.len() as u16).to_le_bytes());
        out.extend(counter.to_le_bytes());
        out.extend(&p);
        let tag = mac(&out[2..]);
        out.extend(tag);
        let crc = CRC.checksum(&out[2..]);
        out.extend(crc.to_le_bytes());
        out
    }

    /// The kind and the payload in `version`.
    fn payload(&self, version: u8) -> (u8, Vec<u8>) {
        let mut p = Vec::with_capacity(MAX_PAYLOAD);
        let kind = match self {
            Frame::Hello(h) => {
                p.push(h.robot_id);
                p.extend(h.firmware_version.to_le_bytes());
                p.extend(h.counts_per_rev_x100.to_le_bytes());
                p.extend(h.wheel_diameter_um.to_le_bytes());
                if version == VERSION_2 {
                    p.extend(h.challenge);
                }
                HELLO
            }
            Frame::Telemetry(t) => {
                p.extend(t.seq.to_le_bytes());
                p.extend(t.time_ms.to_le_bytes());
                p.extend(t.left_counts.to_le_bytes());
                p.extend(t.right_counts.to_le_bytes());
                p.extend(t.ir_distance_mm.to_le_bytes());
                p.extend(t.battery_mv.to_le_bytes());
                p.push(t.status);
                p.extend(t.ack_seq.to_le_bytes());
                TELEMETRY
            }
            Frame::Command(c) => {
                p.extend(c.seq.to_le_bytes());
                p.push(c.mode as u8);
                p.extend(c.left.to_le_bytes());
                p.extend(c.right.to_le_bytes());
                p.extend(c.watchdog_ms.to_le_bytes());
                COMMAND
            }
            Frame::Heartbeat { seq } => {
                p.extend(seq.to_le_bytes());
                HEARTBEAT
            }
            Frame::Auth { challenge } => {
                p.extend(challenge);
                AUTH
            }
        };
        (kind, p)
    }

    fn decode_payload(version: u8, kind: u8, p: &[u8]) -> Result<Frame, FrameError> {
        let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
        let u32_at = |i: usize| u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
        let nonce_at = |i: usize| p.get(i..i + NONCE).map_or([0; NONCE], |n| n.try_into().expect("NONCE bytes"));
        Ok(match kind {
            HELLO => Frame::Hello(Hello {
                robot_id: p[0],
                firmware_version: u16_at(1),
                counts_per_rev_x100: u32_at(3),
                wheel_diameter_um: u32_at(7),
                challenge: nonce_at(11),
            }),
            TELEMETRY => Frame::Telemetry(Telemetry {
                seq: u32_at(0),
                time_ms: u32_at(4),
                left_counts: u32_at(8) as i32,
                right_counts: u32_at(12) as i32,
                ir_distance_mm: u16_at(16),
                battery_mv: u16_at(18),
                status: p[20],
                ack_seq: u32_at(21),
            }),
            COMMAND => Frame::Command(Command {
                seq: u32_at(0),
                mode: match p[4] {
                    0 => MotorMode::Duty,
                    1 => MotorMode::Rpm,
                    m => return Err(FrameError::BadField { kind, field: "mode", value: i64::from(m) }),
                },
                left: u16_at(5) as i16,
                right: u16_at(7) as i16,
                watchdog_ms: u16_at(9),
            }),
            HEARTBEAT => Frame::Heartbeat { seq: u32_at(0) },
            AUTH => Frame::Auth { challenge: nonce_at(0) },
            _ => return Err(FrameError::UnknownKind(kind, version)),
        })
    }
}

/// Why bytes were dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("{0} bytes before a frame start were skipped")]
    Garbage(usize),
    #[error("unknown protocol version {0} (versions {VERSION_1} and {VERSION_2} exist)")]
    UnknownVersion(u8),
    #[error("unknown frame kind {0} in version {1}")]
    UnknownKind(u8, u8),
    #[error("payload length {length} is over the maximum {MAX_PAYLOAD}")]
    Oversized { length: usize },
    #[error("frame kind {kind} must carry {expected} payload bytes, not {length}")]
    BadLength { kind: u8, length: usize, expected: usize },
    #[error("checksum mismatch: frame says {stated:#06x}, content gives {computed:#06x}")]
    BadChecksum { stated: u16, computed: u16 },
    #[error("frame kind {kind}: field {field} has the invalid value {value}")]
    BadField { kind: u8, field: &'static str, value: i64 },
    #[error("the connection closed {0} bytes into a frame")]
    Truncated(usize),
}

/// Dropped input by reason, for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeCounters {
    pub frames: u64,
    pub garbage_bytes: u64,
    pub unknown_version: u64,
    pub unknown_kind: u64,
    pub oversized: u64,
    pub bad_length: u64,
    pub bad_checksum: u64,
    pub bad_field: u64,
    pub truncated: u64,
}

/// `3 garbage bytes, 1 bad checksum` for the counts above zero, or `nothing`.
pub(crate) fn nonzero_counts(counts: &[(u64, &str)]) -> String {
    let named: Vec<String> = counts.iter().filter(|(n, _)| *n > 0).map(|(n, what)| format!("{n} {what}")).collect();
    if named.is_empty() {
        "nothing".into()
    } else {
        named.join(", ")
    }
}

impl std::fmt::Display for DecodeCounters {
    /// `120 frames; dropped: 3 garbage bytes, 1 bad checksum`, naming only what occurred.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let dropped = nonzero_counts(&[
            (self.garbage_bytes, "garbage bytes"),
            (self.unknown_version, "unknown version"),
            (self.unknown_kind, "unknown kind"),
            (self.oversized, "oversized"),
            (self.bad_length, "bad length"),
            (self.bad_checksum, "bad checksum"),
            (self.bad_field, "bad field"),
            (self.truncated, "truncated"),
        ]);
        write!(f, "{} frames; dropped: {dropped}", self.frames)
    }
}

impl std::ops::AddAssign for DecodeCounters {
    fn add_assign(&mut self, o: Self) {
        self.frames += o.frames;
        self.garbage_bytes += o.garbage_bytes;
        self.unknown_version += o.unknown_version;
        self.unknown_kind += o.unknown_kind;
        self.oversized += o.oversized;
        self.bad_length += o.bad_length;
        self.bad_checksum += o.bad_checksum;
        self.bad_field += o.bad_field;
        self.truncated += o.truncated;
    }
}

impl DecodeCounters {
    fn count(&mut self, e: &FrameError) {
        match e {
            FrameError::Garbage(n) => self.garbage_bytes += *n as u64,
            FrameError::UnknownVersion(_) => self.unknown_version += 1,
            FrameError::UnknownKind(..) => self.unknown_kind += 1,
            FrameError::Oversized { .. } => self.oversized += 1,
            FrameError::BadLength { .. } => self.bad_length += 1,
            FrameError::BadChecksum { .. } => self.bad_checksum += 1,
            FrameError::BadField { .. } => self.bad_field += 1,
            FrameError::Truncated(_) => self.truncated += 1,
        }
    }
}

/// A streaming decoder: push received bytes, take frames and errors. It holds at most one
/// frame's worth of bytes, whatever it is fed.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    pub counters: DecodeCounters,
}

/// The frames (and dropped input) of the bytes pushed so far; `None` when more bytes are
/// needed, after which pushing more continues the stream.
impl Iterator for Decoder {
    type Item = Result<Packet, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        let r = self.step()?;
        match &r {
            Ok(_) => self.counters.frames += 1,
            Err(e) => self.counters.count(e),
        }
        Some(r)
    }
}

impl Decoder {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// At the end of the stream: a partial frame left over.
    pub fn finish(&mut self) -> Option<FrameError> {
        let n = std::mem::take(&mut self.buf).len();
        (n > 0).then(|| {
            let e = FrameError::Truncated(n);
            self.counters.count(&e);
            e
        })
    }

    fn drop_front(&mut self, n: usize) {
        self.buf.drain(..n.min(self.buf.len()));
    }

    fn step(&mut self) -> Option<Result<Packet, FrameError>> {
        // Resynchronize on the magic.
        let start = self.buf.windows(2).position(|w| w == MAGIC);
        match start {
            Some(0) => {}
            Some(n) => {
                self.drop_front(n);
                return Some(Err(FrameError::Garbage(n)));
            }
            None => {
                // Keep a last byte that may begin a magic.
                let keep = usize::from(self.buf.last() == Some(&MAGIC[0]));
                let n = self.buf.len() - keep;
                if n == 0 {
                    return None;
                }
                self.drop_front(n);
                return Some(Err(FrameError::Garbage(n)));
            }
        }
        if self.buf.len() < HEADER {
            return None;
        }
        let (version, kind) = (self.buf[2], self.buf[3]);
        let length = usize::from(u16::from_le_bytes([self.buf[4], self.buf[5]]));
        if length > MAX_PAYLOAD {
            // The length cannot be trusted: skip the magic only and resynchronize.
            self.drop_front(2);
            return Some(Err(FrameError::Oversized { length }));
        }
        // An unknown version is taken to have version 1's layout to skip it whole.
        let seal = if version == VERSION_2 { COUNTER + TAG } else { 0 };
        let total = HEADER + seal + length + CHECKSUM;
        if self.buf.len() < total {
            return None;
        }
        let stated = u16::from_le_bytes([self.buf[total - 2], self.buf[total - 1]]);
        let computed = CRC.checksum(&self.buf[2..total - 2]);
        if stated != computed {
            self.drop_front(2);
            return Some(Err(FrameError::BadChecksum { stated, computed }));
        }
        // A well-formed frame from here on: it is consumed whatever its content.
        let frame: Vec<u8> = self.buf[..total].to_vec();
        self.drop_front(total);
        if version != VERSION_1 && version != VERSION_2 {
            return Some(Err(FrameError::UnknownVersion(version)));
        }
        let Some(expected) = payload_len(version, kind) else { return Some(Err(FrameError::UnknownKind(kind, version))) };
        if length != expected {
            return Some(Err(FrameError::BadLength { kind, length, expected }));
        }
        let start = HEADER + if version == VERSION_2 { COUNTER } else { 0 };
        let seal = (version == VERSION_2).then(|| Seal {
            counter: u32::from_le_bytes(frame[HEADER..HEADER + COUNTER].try_into().expect("counter bytes")),
            tag: frame[start + length..start + length + TAG].try_into().expect("tag bytes"),
            signed: frame[2..start + length].to_vec(),
        });
        Some(Frame::decode_payload(version, kind, &frame[start..start + length]).map(|frame| Packet { frame, seal }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames() -> Vec<Frame> {
        vec![
            Frame::Hello(Hello { robot_id: 2, firmware_version: 7, counts_per_rev_x100: 90972, wheel_diameter_um: 39000, challenge: [0; NONCE] }),
            Frame::Telemetry(Telemetry {
                seq: 9,
                time_ms: 1234,
                left_counts: -5,
                right_counts: 70000,
                ir_distance_mm: 120,
                battery_mv: 4800,
                status: status::LOW_BATTERY,
                ack_seq: 8,
            }),
            Frame::Command(Command { seq: u32::MAX, mode: MotorMode::Duty, left: -400, right: 400, watchdog_ms: 300 }),
            Frame::Heartbeat { seq: 3 },
        ]
    }

    fn decode_all(bytes: &[u8]) -> (Vec<Frame>, Vec<FrameError>, Decoder) {
        let mut d = Decoder::default();
        d.push(bytes);
        let (mut ok, mut bad) = (Vec::new(), Vec::new());
        for r in d.by_ref() {
            match r {
                Ok(p) => ok.push(p.frame),
                Err(e) => bad.push(e),
            }
        }
        bad.extend(d.finish());
        (ok, bad, d)
    }

    #[test]
    fn frames_round_trip_whole_and_byte_by_byte() {
        let bytes: Vec<u8> = frames().iter().flat_map(Frame::encode_v1).collect();
        assert_eq!(decode_all(&bytes).0, frames());
        let mut d = Decoder::default();
        let mut got = Vec::new();
        for b in &bytes {
            d.push(std::slice::from_ref(b));
            for r in d.by_ref() {
                got.push(r.unwrap().frame);
            }
        }
        assert_eq!(got, frames());
    }

    #[test]
    fn version_2_frames_carry_their_counter_tag_and_challenges() {
        let mut all = frames();
        all[0] = Frame::Hello(Hello { robot_id: 2, firmware_version: 7, counts_per_rev_x100: 1, wheel_diameter_um: 2, challenge: [7; NONCE] });
        all.push(Frame::Auth { challenge: [9; NONCE] });
        // A stand-in tag: the first bytes of what it covers.
        let mac = |signed: &[u8]| -> [u8; TAG] { std::array::from_fn(|i| signed.get(i).copied().unwrap_or(0xEE)) };
        let bytes: Vec<u8> = all.iter().enumerate().flat_map(|(i, f)| f.encode_v2(100 + i as u32, mac)).collect();
        let mut d = Decoder::default();
        d.push(&bytes);
        let packets: Vec<Packet> = d.by_ref().map(Result::unwrap).collect();
        assert_eq!(packets.iter().map(|p| p.frame).collect::<Vec<_>>(), all);
        for (i, p) in packets.iter().enumerate() {
            let seal = p.seal.as_ref().unwrap();
            assert_eq!(seal.counter, 100 + i as u32);
            assert_eq!(seal.tag, mac(&seal.signed));
            // Version, kind, length, counter, payload.
            assert_eq!(seal.signed[0], VERSION_2);
            assert_eq!(&seal.signed[4..8], &(100 + i as u32).to_le_bytes());
        }
        // AUTH does not exist in version 1, nor a HELLO with a challenge.
        let mut auth_v1 = Frame::Auth { challenge: [9; NONCE] }.encode_v2(1, mac);
        auth_v1.drain(6..10);
        auth_v1.truncate(auth_v1.len() - TAG - 2);
        auth_v1[2] = VERSION_1;
        let crc = CRC.checksum(&auth_v1[2..]);
        auth_v1.extend(crc.to_le_bytes());
        assert_eq!(decode_all(&auth_v1).1, [FrameError::UnknownKind(5, 1)]);
    }

    #[test]
    fn the_checksum_is_crc16_ccitt_false() {
        // The standard check value of CRC-16/CCITT-FALSE.
        assert_eq!(CRC.checksum(b"123456789"), 0x29B1);
        let f = Frame::Heartbeat { seq: 0x0403_0201 }.encode_v1();
        assert_eq!(f, [0x5A, 0x55, 1, 4, 4, 0, 1, 2, 3, 4, f[10], f[11]]);
        assert_eq!(u16::from_le_bytes([f[10], f[11]]), CRC.checksum(&[1, 4, 4, 0, 1, 2, 3, 4]));
    }

    #[test]
    fn bad_frames_are_counted_and_the_next_good_one_is_found() {
        let good = Frame::Heartbeat { seq: 1 }.encode_v1();
        let mut corrupt = good.clone();
        corrupt[7] ^= 0xFF;
        let mut version = Frame::Heartbeat { seq: 2 }.encode_v1();
        version[2] = 9;
        let n = version.len();
        let crc = CRC.checksum(&version[2..n - 2]).to_le_bytes();
        version[n - 2..].copy_from_slice(&crc);
        let mut oversized = good.clone();
        oversized[4] = 200;
        let stream = [&b"noise"[..], &corrupt, &version, &oversized, &good, &good[..5]].concat();
        let (ok, bad, d) = decode_all(&stream);
        assert_eq!(ok, [Frame::Heartbeat { seq: 1 }]);
        assert!(bad.contains(&FrameError::Garbage(5)), "{bad:?}");
        assert!(bad.iter().any(|e| matches!(e, FrameError::BadChecksum { .. })));
        assert!(bad.contains(&FrameError::UnknownVersion(9)));
        assert!(bad.contains(&FrameError::Oversized { length: 200 }));
        assert!(bad.contains(&FrameError::Truncated(5)));
        assert_eq!(d.counters.frames, 1);
        assert_eq!((d.counters.bad_checksum, d.counters.unknown_version, d.counters.oversized, d.counters.truncated), (1, 1, 1, 1));
    }

    #[test]
    fn commands_out_of_range_are_recognized() {
        let c = Command { seq: 1, mode: MotorMode::Duty, left: 401, right: 0, watchdog_ms: 300 };
        assert!(!c.in_range());
        assert!(Command { left: 400, ..c }.in_range());
        assert!(!Command { left: 0, watchdog_ms: 10, ..c }.in_range());
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_the_buffer_stays_bounded() {
        // A seeded byte soup with frames mixed in: the decoder must neither panic nor grow.
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut d = Decoder::default();
        let mut good = 0;
        for i in 0..20_000 {
            let chunk: Vec<u8> = if i % 7 == 0 {
                good += 1;
                Frame::Heartbeat { seq: i }.encode_v1()
            } else {
                (0..(rnd() % 64)).map(|_| if rnd() % 5 == 0 { MAGIC[(rnd() % 2) as usize] } else { rnd() as u8 }).collect()
            };
            d.push(&chunk);
            while d.next().is_some() {}
            assert!(d.buf.len() < MAX_FRAME, "{} bytes held", d.buf.len());
        }
        // Most clean frames survive the noise around them.
        assert!(d.counters.frames * 10 >= good * 5, "{} of {good}", d.counters.frames);
    }
}
