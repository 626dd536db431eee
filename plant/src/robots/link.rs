//! Version 2 of the Zumo link (`robot_bridge_node/PROTOCOL.md`): a pre-shared key per
//! robot, a fresh challenge from each side in the handshake, session keys per direction
//! derived from both, and on every later frame a counter and a truncated HMAC-SHA256 tag.
//! The protocol is this project's own, so its state machine is written here; the
//! primitives are the RustCrypto `hmac` and `sha2` crates, whose tag check runs in constant
//! time.

use hmac::{Hmac, Mac};
use sha2::Sha256;

use super::protocol::{Frame, Packet, NONCE, TAG, VERSION_1, VERSION_2};

type HmacSha256 = Hmac<Sha256>;

/// Length of a robot's pre-shared key [bytes].
pub const KEY_BYTES: usize = 32;

/// A robot's pre-shared key. Never printed.
#[derive(Clone, PartialEq, Eq)]
pub struct LinkKey([u8; KEY_BYTES]);

impl std::fmt::Debug for LinkKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LinkKey(..)")
    }
}

/// Why a key file was refused.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("cannot read the robot key {path}: {source}")]
    Read { path: std::path::PathBuf, source: std::io::Error },
    #[error("cannot write the robot key {path}: {source}")]
    Write { path: std::path::PathBuf, source: std::io::Error },
    #[error("the robot key {path} must be {} hexadecimal digits on one line: {reason}", 2 * KEY_BYTES)]
    Format { path: std::path::PathBuf, reason: String },
    #[error("the robot key {path} can be read by others (mode {mode:04o}): `chmod 600` it")]
    Exposed { path: std::path::PathBuf, mode: u32 },
}

/// Fresh random bytes from the operating system: challenges must be unpredictable, so
/// they are never drawn from a run's seed (they change no result of a run).
fn random<const N: usize>() -> [u8; N] {
    use rand::RngCore as _;
    let mut bytes = [0; N];
    rand::rngs::OsRng.fill_bytes(&mut bytes);
    bytes
}

impl LinkKey {
    pub fn generate() -> Self {
        Self(random())
    }

    /// The key in `text`: hexadecimal digits, surrounding white space ignored.
    pub fn parse(text: &str) -> Result<Self, String> {
        let text = text.trim();
        if text.len() != 2 * KEY_BYTES {
            return Err(format!("{} characters", text.len()));
        }
        let mut key = [0; KEY_BYTES];
        for (i, byte) in key.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16)
                .map_err(|_| format!("`{}` at character {} is no hexadecimal byte", &text[2 * i..2 * i + 2], 2 * i + 1))?;
        }
        Ok(Self(key))
    }

    /// Reads a key file; one that others may read is refused, as ssh refuses such keys.
    pub fn load(path: &std::path::Path) -> Result<Self, KeyError> {
        use std::os::unix::fs::PermissionsExt as _;
        let read = |source| KeyError::Read { path: path.to_owned(), source };
        let mode = std::fs::metadata(path).map_err(read)?.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(KeyError::Exposed { path: path.to_owned(), mode });
        }
        let text = std::fs::read_to_string(path).map_err(read)?;
        Self::parse(&text).map_err(|reason| KeyError::Format { path: path.to_owned(), reason })
    }

    /// Writes a new key to `path` (which must not exist), readable by its owner only.
    pub fn create(path: &std::path::Path) -> Result<Self, KeyError> {
        use std::io::Write as _;
        use std::os::unix::fs::OpenOptionsExt as _;
        let key = Self::generate();
        let hex: String = key.0.iter().map(|b| format!("{b:02x}")).collect();
        let write = |source| KeyError::Write { path: path.to_owned(), source };
        let mut file = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(path).map_err(write)?;
        writeln!(file, "{hex}").map_err(write)?;
        Ok(key)
    }
}

/// How one end of a link speaks.
#[derive(Debug, Clone)]
pub enum Security {
    /// Version 1: no authentication at all.
    Version1,
    /// Version 2 with the robot's key.
    Version2(LinkKey),
}

impl Security {
    pub fn version(&self) -> u8 {
        match self {
            Security::Version1 => VERSION_1,
            Security::Version2(_) => VERSION_2,
        }
    }
}

/// Why a well-formed frame was not acted on.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LinkError {
    #[error("a version {got} frame on a version {expected} link")]
    WrongVersion { got: u8, expected: u8 },
    #[error("the {kind} frame's tag is wrong: another key, or altered on the way")]
    BadTag { kind: &'static str },
    #[error("the {kind} frame's counter {counter} is not above the last one accepted, {last}: replayed or reordered")]
    Replayed { kind: &'static str, counter: u32, last: u32 },
    #[error("a {kind} frame before the handshake completed")]
    NotAuthenticated { kind: &'static str },
    #[error("a {kind} frame, which this end does not take {when}")]
    Unexpected { kind: &'static str, when: &'static str },
    #[error("the frame counter is used up: the link must be opened again")]
    CounterExhausted,
}

/// Frames refused by reason, for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    pub authenticated: u64,
    pub wrong_version: u64,
    pub bad_tag: u64,
    pub replayed: u64,
    pub unauthenticated: u64,
    pub unexpected: u64,
}

impl LinkCounters {
    /// Every refused frame.
    pub fn refused(&self) -> u64 {
        self.wrong_version + self.bad_tag + self.replayed + self.unauthenticated + self.unexpected
    }

    fn count(&mut self, e: &LinkError) {
        match e {
            LinkError::WrongVersion { .. } => self.wrong_version += 1,
            LinkError::BadTag { .. } => self.bad_tag += 1,
            LinkError::Replayed { .. } => self.replayed += 1,
            LinkError::NotAuthenticated { .. } => self.unauthenticated += 1,
            LinkError::Unexpected { .. } | LinkError::CounterExhausted => self.unexpected += 1,
        }
    }
}

impl std::ops::AddAssign for LinkCounters {
    fn add_assign(&mut self, o: Self) {
        self.authenticated += o.authenticated;
        self.wrong_version += o.wrong_version;
        self.bad_tag += o.bad_tag;
        self.replayed += o.replayed;
        self.unauthenticated += o.unauthenticated;
        self.unexpected += o.unexpected;
    }
}

impl std::fmt::Display for LinkCounters {
    /// `52 authenticated; refused: 3 bad tag`, naming only what occurred.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let refused = super::protocol::nonzero_counts(&[
            (self.wrong_version, "wrong version"),
            (self.bad_tag, "bad tag"),
            (self.replayed, "replayed"),
            (self.unauthenticated, "before the handshake"),
            (self.unexpected, "unexpected"),
        ]);
        write!(f, "{} authenticated; refused: {refused}", self.authenticated)
    }
}

fn kind(frame: &Frame) -> &'static str {
    match frame {
        Frame::Hello(_) => "HELLO",
        Frame::Telemetry(_) => "TELEMETRY",
        Frame::Command(_) => "COMMAND",
        Frame::Heartbeat { .. } => "HEARTBEAT",
        Frame::Auth { .. } => "AUTH",
    }
}

fn hmac(key: &[u8], parts: &[&[u8]]) -> HmacSha256 {
    let mut mac = HmacSha256::new_from_slice(key).expect("HMAC takes keys of any length");
    for p in parts {
        mac.update(p);
    }
    mac
}

fn tag(key: &[u8], parts: &[&[u8]]) -> [u8; TAG] {
    hmac(key, parts).finalize().into_bytes()[..TAG].try_into().expect("TAG bytes of a SHA-256")
}

/// The session keys, one per direction, from the key and both challenges.
fn session_keys(key: &LinkKey, robot_challenge: &[u8; NONCE], pc_challenge: &[u8; NONCE]) -> SessionKeys {
    let derive = |label: &[u8]| -> [u8; 32] { hmac(&key.0, &[label, robot_challenge, pc_challenge]).finalize().into_bytes().into() };
    SessionKeys { pc_to_robot: derive(b"zumo link v2 pc to robot"), robot_to_pc: derive(b"zumo link v2 robot to pc") }
}

#[derive(Clone)]
struct SessionKeys {
    pc_to_robot: [u8; 32],
    robot_to_pc: [u8; 32],
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Side {
    Pc,
    Robot,
}

enum State {
    /// Version 1: every well-formed frame is taken.
    Open,
    /// The PC, version 2: waiting for the robot's HELLO.
    AwaitHello,
    /// The robot, version 2: HELLO sent with this challenge, waiting for AUTH.
    AwaitAuth { challenge: [u8; NONCE] },
    /// Version 2, both challenges exchanged.
    Established {
        send: [u8; 32],
        receive: [u8; 32],
        sent: u32,
        received: u32,
        /// The peer has shown it holds the session keys (the PC: the first tagged frame
        /// from the robot; the robot: AUTH).
        confirmed: bool,
    },
}

/// What a frame taken in gave.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Opened {
    /// The frame to act on: authenticated in version 2 (a HELLO by the key, but its
    /// freshness only once [`LinkEnd::authenticated`]).
    pub frame: Option<Frame>,
    /// Bytes the handshake answers with, to send as they are.
    pub reply: Option<Vec<u8>>,
}

/// One end of one connection: it seals the frames it sends and opens the ones it receives.
pub struct LinkEnd {
    side: Side,
    security: Security,
    state: State,
    pub counters: LinkCounters,
}

impl LinkEnd {
    /// The PC's end, which connects and waits for the robot's HELLO.
    pub fn pc(security: Security) -> Self {
        let state = match security {
            Security::Version1 => State::Open,
            Security::Version2(_) => State::AwaitHello,
        };
        Self { side: Side::Pc, security, state, counters: LinkCounters::default() }
    }

    /// The robot's end and the HELLO it sends first (with a fresh challenge in version 2).
    pub fn robot(security: Security, hello: super::protocol::Hello) -> (Self, Vec<u8>) {
        match &security {
            Security::Version1 => {
                (Self { side: Side::Robot, security, state: State::Open, counters: LinkCounters::default() }, Frame::Hello(hello).encode_v1())
            }
            Security::Version2(key) => {
                let challenge = random();
                let hello = Frame::Hello(super::protocol::Hello { challenge, ..hello }).encode_v2(0, |signed| tag(&key.0, &[signed]));
                (Self { side: Side::Robot, security, state: State::AwaitAuth { challenge }, counters: LinkCounters::default() }, hello)
            }
        }
    }

    /// Version 1, or version 2 with the handshake completed and confirmed by the peer.
    pub fn authenticated(&self) -> bool {
        match self.state {
            State::Open => true,
            State::Established { confirmed, .. } => confirmed,
            State::AwaitHello | State::AwaitAuth { .. } => false,
        }
    }

    pub fn version(&self) -> u8 {
        self.security.version()
    }

    /// The bytes that send `frame`; in version 2 only once the handshake is done.
    pub fn seal(&mut self, frame: &Frame) -> Result<Vec<u8>, LinkError> {
        match &mut self.state {
            State::Open => Ok(frame.encode_v1()),
            State::Established { send, sent, .. } => {
                *sent = sent.checked_add(1).ok_or(LinkError::CounterExhausted)?;
                Ok(frame.encode_v2(*sent, |signed| tag(send, &[signed])))
            }
            State::AwaitHello | State::AwaitAuth { .. } => Err(LinkError::NotAuthenticated { kind: kind(frame) }),
        }
    }

    /// Takes in a received packet; refused ones are counted.
    pub fn open(&mut self, packet: Packet) -> Result<Opened, LinkError> {
        let r = self.take(packet);
        match &r {
            Ok(o) if o.frame.is_some() => self.counters.authenticated += 1,
            Ok(_) => {}
            Err(e) => self.counters.count(e),
        }
        r
    }

    fn take(&mut self, packet: Packet) -> Result<Opened, LinkError> {
        let Packet { frame, seal } = packet;
        let k = kind(&frame);
        let (Security::Version2(key), Some(seal)) = (&self.security, &seal) else {
            return match (&self.security, seal) {
                (Security::Version1, None) => Ok(Opened { frame: Some(frame), reply: None }),
                (s, _) => Err(LinkError::WrongVersion { got: if s.version() == VERSION_1 { VERSION_2 } else { VERSION_1 }, expected: s.version() }),
            };
        };
        let checks = |key: &[u8], extra: &[u8]| hmac(key, &[&seal.signed, extra]).verify_truncated_left(&seal.tag).map_err(|_| LinkError::BadTag { kind: k });
        match (&mut self.state, self.side, frame) {
            (State::AwaitHello, Side::Pc, Frame::Hello(hello)) if seal.counter == 0 => {
                checks(&key.0, &[])?;
                let challenge = random();
                let keys = session_keys(key, &hello.challenge, &challenge);
                // AUTH proves the key on this very HELLO: its tag covers the robot's challenge.
                let reply = Frame::Auth { challenge }.encode_v2(0, |signed| tag(&key.0, &[signed, &hello.challenge]));
                self.state = State::Established { send: keys.pc_to_robot, receive: keys.robot_to_pc, sent: 0, received: 0, confirmed: false };
                Ok(Opened { frame: Some(Frame::Hello(hello)), reply: Some(reply) })
            }
            (State::AwaitAuth { challenge }, Side::Robot, f @ Frame::Auth { challenge: pc_challenge }) if seal.counter == 0 => {
                checks(&key.0, challenge)?;
                let keys = session_keys(key, challenge, &pc_challenge);
                self.state = State::Established { send: keys.robot_to_pc, receive: keys.pc_to_robot, sent: 0, received: 0, confirmed: true };
                Ok(Opened { frame: Some(f), reply: None })
            }
            (State::AwaitHello | State::AwaitAuth { .. }, _, _) => Err(LinkError::NotAuthenticated { kind: k }),
            (State::Established { .. }, _, Frame::Hello(_) | Frame::Auth { .. }) => Err(LinkError::Unexpected { kind: k, when: "after the handshake" }),
            (State::Established { receive, received, confirmed, .. }, _, frame) => {
                checks(receive.as_slice(), &[])?;
                if seal.counter <= *received {
                    return Err(LinkError::Replayed { kind: k, counter: seal.counter, last: *received });
                }
                *received = seal.counter;
                *confirmed = true;
                Ok(Opened { frame: Some(frame), reply: None })
            }
            (State::Open, ..) => unreachable!("a version 1 end has no key"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robots::protocol::{Command, Decoder, Hello, MotorMode, Telemetry};

    fn hello() -> Hello {
        Hello { robot_id: 3, firmware_version: 2, counts_per_rev_x100: 90972, wheel_diameter_um: 39000, challenge: [0; NONCE] }
    }

    fn telemetry(seq: u32) -> Frame {
        Frame::Telemetry(Telemetry { seq, time_ms: 20 * seq, left_counts: 5, right_counts: 5, ir_distance_mm: 0, battery_mv: 5000, status: 0, ack_seq: 0 })
    }

    fn command(seq: u32) -> Frame {
        Frame::Command(Command { seq, mode: MotorMode::Duty, left: 100, right: 100, watchdog_ms: 300 })
    }

    /// The one packet in `bytes`.
    fn packet(bytes: &[u8]) -> Packet {
        let mut d = Decoder::default();
        d.push(bytes);
        let p = d.next().expect("a frame").expect("well formed");
        assert!(d.next().is_none());
        p
    }

    /// A completed handshake between a robot and a PC with these keys.
    fn handshake(robot_key: &LinkKey, pc_key: &LinkKey) -> (LinkEnd, LinkEnd, Result<(), LinkError>) {
        let (mut robot, hello_bytes) = LinkEnd::robot(Security::Version2(robot_key.clone()), hello());
        let mut pc = LinkEnd::pc(Security::Version2(pc_key.clone()));
        let r = pc.open(packet(&hello_bytes)).and_then(|o| robot.open(packet(&o.reply.expect("AUTH")))).map(|_| ());
        (robot, pc, r)
    }

    #[test]
    fn hmac_sha256_is_the_rfc_4231_one() {
        // RFC 4231, test case 2.
        let mac = hmac(b"Jefe", &[b"what do ya want ", b"for nothing?"]).finalize().into_bytes();
        let hex: String = mac.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843");
    }

    #[test]
    fn a_handshake_with_the_same_key_authenticates_both_directions() {
        let key = LinkKey::generate();
        let (mut robot, mut pc, r) = handshake(&key, &key);
        r.unwrap();
        assert!(robot.authenticated());
        assert!(!pc.authenticated(), "the PC has not yet seen the robot use the session");
        let t = robot.seal(&telemetry(0)).unwrap();
        assert_eq!(pc.open(packet(&t)).unwrap().frame, Some(telemetry(0)));
        assert!(pc.authenticated());
        let c = pc.seal(&command(1)).unwrap();
        assert_eq!(robot.open(packet(&c)).unwrap().frame, Some(command(1)));
        assert_eq!((pc.counters.authenticated, robot.counters.authenticated), (2, 2));
    }

    #[test]
    fn another_key_fails_the_handshake_and_nothing_is_taken_before_it() {
        let (mut robot, _, r) = handshake(&LinkKey::generate(), &LinkKey::generate());
        assert_eq!(r, Err(LinkError::BadTag { kind: "HELLO" }));
        // A command sealed under a key of its own, or sent before any AUTH, moves nothing.
        let mut stranger = LinkEnd::pc(Security::Version2(LinkKey::generate()));
        assert_eq!(stranger.seal(&command(1)), Err(LinkError::NotAuthenticated { kind: "COMMAND" }));
        let forged = command(1).encode_v2(1, |_| [0; TAG]);
        assert_eq!(robot.open(packet(&forged)), Err(LinkError::NotAuthenticated { kind: "COMMAND" }));
        // An AUTH made with another key is refused.
        let forged_auth = Frame::Auth { challenge: [1; NONCE] }.encode_v2(0, |s| tag(&[9; 32], &[s]));
        assert_eq!(robot.open(packet(&forged_auth)), Err(LinkError::BadTag { kind: "AUTH" }));
        assert!(!robot.authenticated());
        assert_eq!(robot.counters.refused(), 2);
    }

    #[test]
    fn replayed_reflected_altered_and_old_session_frames_are_refused() {
        let key = LinkKey::generate();
        let (mut robot, mut pc, r) = handshake(&key, &key);
        r.unwrap();
        let c1 = pc.seal(&command(1)).unwrap();
        let c2 = pc.seal(&command(2)).unwrap();
        robot.open(packet(&c2)).unwrap();
        // Older counters, the same frame twice.
        assert_eq!(robot.open(packet(&c1)), Err(LinkError::Replayed { kind: "COMMAND", counter: 1, last: 2 }));
        assert!(matches!(robot.open(packet(&c2)), Err(LinkError::Replayed { .. })));
        // A frame of the PC sent back to it: the directions have their own keys.
        assert_eq!(pc.open(packet(&c2)), Err(LinkError::BadTag { kind: "COMMAND" }));
        // One altered byte of the payload, with the checksum made right again.
        let mut altered = pc.seal(&command(3)).unwrap();
        altered[14] ^= 1;
        let n = altered.len();
        let crc = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740).checksum(&altered[2..n - 2]);
        altered[n - 2..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(robot.open(packet(&altered)), Err(LinkError::BadTag { kind: "COMMAND" }));
        // A frame of this session on the next one: fresh challenges, other keys.
        let (mut next, _, r) = handshake(&key, &key);
        r.unwrap();
        let c4 = pc.seal(&command(4)).unwrap();
        assert_eq!(next.open(packet(&c4)), Err(LinkError::BadTag { kind: "COMMAND" }));
        // A HELLO recorded earlier, replayed to the PC mid-session.
        let (_, old_hello) = LinkEnd::robot(Security::Version2(key.clone()), hello());
        assert_eq!(pc.open(packet(&old_hello)), Err(LinkError::Unexpected { kind: "HELLO", when: "after the handshake" }));
    }

    #[test]
    fn versions_do_not_mix() {
        let key = LinkKey::generate();
        let (_, v1_hello) = LinkEnd::robot(Security::Version1, hello());
        let mut pc = LinkEnd::pc(Security::Version2(key.clone()));
        assert_eq!(pc.open(packet(&v1_hello)), Err(LinkError::WrongVersion { got: 1, expected: 2 }));
        let (_, v2_hello) = LinkEnd::robot(Security::Version2(key), hello());
        let mut old = LinkEnd::pc(Security::Version1);
        assert_eq!(old.open(packet(&v2_hello)), Err(LinkError::WrongVersion { got: 2, expected: 1 }));
        // Version 1 takes anything well formed, and seals nothing.
        assert_eq!(old.open(packet(&telemetry(1).encode_v1())).unwrap().frame, Some(telemetry(1)));
        assert_eq!(old.seal(&command(1)).unwrap(), command(1).encode_v1());
    }

    #[test]
    fn key_files_are_written_private_and_refused_when_exposed_or_malformed() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("robot1.key");
        let key = LinkKey::create(&path).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        assert_eq!(LinkKey::load(&path).unwrap(), key);
        assert!(matches!(LinkKey::create(&path), Err(KeyError::Write { .. })), "an existing key is never replaced");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = LinkKey::load(&path).unwrap_err();
        assert!(e.to_string().contains("mode 0644") && e.to_string().contains("chmod 600"), "{e}");
        let short = dir.path().join("short.key");
        std::fs::write(&short, "abcd\n").unwrap();
        std::fs::set_permissions(&short, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert!(LinkKey::load(&short).unwrap_err().to_string().contains("4 characters"));
        assert!(LinkKey::parse(&"zz".repeat(32)).unwrap_err().contains("`zz` at character 1"));
        assert_eq!(format!("{key:?}"), "LinkKey(..)");
    }
}
