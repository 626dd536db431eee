//! The Zumo link protocol (`robot_bridge_node/PROTOCOL.md`): framing, checksums and
//! payloads, with a streaming decoder that resynchronizes after bad input and counts every frame it drops.

/// First two bytes of every frame.
pub const MAGIC: [u8; 2] = [0x5A, 0x55];
pub const VERSION: u8 = 1;
/// Largest payload [bytes].
pub const MAX_PAYLOAD: usize = 48;
/// Magic, version, kind, length.
const HEADER: usize = 6;
const CHECKSUM: usize = 2;
/// Largest frame [bytes].
pub const MAX_FRAME: usize = HEADER + MAX_PAYLOAD + CHECKSUM;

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
    Heartbeat { seq: u32 },
}

const HELLO: u8 = 1;
const TELEMETRY: u8 = 2;
const COMMAND: u8 = 3;
const HEARTBEAT: u8 = 4;

/// Payload size of each kind [bytes].
fn payload_len(kind: u8) -> Option<usize> {
    Some(match kind {
        HELLO => 11,
        TELEMETRY => 25,
        COMMAND => 11,
        HEARTBEAT => 4,
        _ => return None,
    })
}

impl Frame {
    /// The frame on the wire.
    pub fn encode(&self) -> Vec<u8> {
        let mut p = Vec::with_capacity(MAX_PAYLOAD);
        let kind = match self {
            Frame::Hello(h) => {
                p.push(h.robot_id);
                p.extend(h.firmware_version.to_le_bytes());
                p.extend(h.counts_per_rev_x100.to_le_bytes());
                p.extend(h.wheel_diameter_um.to_le_bytes());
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
        };
        let mut out = Vec::with_capacity(HEADER + p.len() + CHECKSUM);
        out.extend(MAGIC);
        out.push(VERSION);
        out.push(kind);
        out.extend((p.len() as u16).to_le_bytes());
        out.extend(&p);
        let crc = CRC.checksum(&out[2..]);
        out.extend(crc.to_le_bytes());
        out
    }

    fn decode_payload(kind: u8, p: &[u8]) -> Result<Frame, FrameError> {
        let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
        let u32_at = |i: usize| u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
        Ok(match kind {
            HELLO => Frame::Hello(Hello { robot_id: p[0], firmware_version: u16_at(1), counts_per_rev_x100: u32_at(3), wheel_diameter_um: u32_at(7) }),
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
            _ => return Err(FrameError::UnknownKind(kind)),
        })
    }
}

/// Why bytes were dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("{0} bytes before a frame start were skipped")]
    Garbage(usize),
    #[error("unknown protocol version {0} (this side speaks {VERSION})")]
    UnknownVersion(u8),
    #[error("unknown frame kind {0}")]
    UnknownKind(u8),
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

impl std::fmt::Display for DecodeCounters {
    /// `120 frames; dropped: 3 garbage bytes, 1 bad checksum`, naming only what occurred.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let dropped: Vec<String> = [
            (self.garbage_bytes, "garbage bytes"),
            (self.unknown_version, "unknown version"),
            (self.unknown_kind, "unknown kind"),
            (self.oversized, "oversized"),
            (self.bad_length, "bad length"),
            (self.bad_checksum, "bad checksum"),
            (self.bad_field, "bad field"),
            (self.truncated, "truncated"),
        ]
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} {what}"))
        .collect();
        write!(f, "{} frames; dropped: {}", self.frames, if dropped.is_empty() { "nothing".into() } else { dropped.join(", ") })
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
            FrameError::UnknownKind(_) => self.unknown_kind += 1,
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
    type Item = Result<Frame, FrameError>;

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

    fn step(&mut self) -> Option<Result<Frame, FrameError>> {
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
        let total = HEADER + length + CHECKSUM;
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
        let payload: Vec<u8> = self.buf[HEADER..HEADER + length].to_vec();
        self.drop_front(total);
        if version != VERSION {
            return Some(Err(FrameError::UnknownVersion(version)));
        }
        let Some(expected) = payload_len(kind) else { return Some(Err(FrameError::UnknownKind(kind))) };
        if length != expected {
            return Some(Err(FrameError::BadLength { kind, length, expected }));
        }
        Some(Frame::decode_payload(kind, &payload))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames() -> Vec<Frame> {
        vec![
            Frame::Hello(Hello { robot_id: 2, firmware_version: 7, counts_per_rev_x100: 90972, wheel_diameter_um: 39000 }),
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
                Ok(f) => ok.push(f),
                Err(e) => bad.push(e),
            }
        }
        bad.extend(d.finish());
        (ok, bad, d)
    }

    #[test]
    fn frames_round_trip_whole_and_byte_by_byte() {
        let bytes: Vec<u8> = frames().iter().flat_map(Frame::encode).collect();
        assert_eq!(decode_all(&bytes).0, frames());
        let mut d = Decoder::default();
        let mut got = Vec::new();
        for b in &bytes {
            d.push(std::slice::from_ref(b));
            for r in d.by_ref() {
                got.push(r.unwrap());
            }
        }
        assert_eq!(got, frames());
    }

    #[test]
    fn the_checksum_is_crc16_ccitt_false() {
        // The standard check value of CRC-16/CCITT-FALSE.
        assert_eq!(CRC.checksum(b"123456789"), 0x29B1);
        let f = Frame::Heartbeat { seq: 0x0403_0201 }.encode();
        assert_eq!(f, [0x5A, 0x55, 1, 4, 4, 0, 1, 2, 3, 4, f[10], f[11]]);
        assert_eq!(u16::from_le_bytes([f[10], f[11]]), CRC.checksum(&[1, 4, 4, 0, 1, 2, 3, 4]));
    }

    #[test]
    fn bad_frames_are_counted_and_the_next_good_one_is_found() {
        let good = Frame::Heartbeat { seq: 1 }.encode();
        let mut corrupt = good.clone();
        corrupt[7] ^= 0xFF;
        let mut version = Frame::Heartbeat { seq: 2 }.encode();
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
                Frame::Heartbeat { seq: i }.encode()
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
