//! DDS Security the SROS2 way: a keystore of enclaves, one per node, chosen by ROS 2's
//! variables, each enclave checked before the participant is made so that a refusal names
//! the file and the reason.
//!
//! - `ROS_SECURITY_ENABLE=true` turns it on; `ROS_SECURITY_KEYSTORE` is the keystore.
//! - `ROS_SECURITY_STRATEGY=Enforce`: a node without a usable enclave does not start;
//!   `Permissive` (the default, as in ROS 2): it starts unsecured and says so.
//! - The enclave: `ROS_SECURITY_ENCLAVE_OVERRIDE`, else `--ros-args --enclave PATH`, else
//!   `/platoon/<node name>`.
//!
//! RustDDS checks signatures and the grant's validity but not a certificate's dates, and
//! its refusals are terse: [`Enclave::check`] checks both first, and a certificate's grant
//! is made with the certificate's own validity, so a peer whose certificate has expired is
//! refused by the others too.

mod keystore;
pub mod policy;

use std::path::{Path, PathBuf};

pub use keystore::{Keystore, DEFAULT_VALID_DAYS, ENCLAVE_FILES, MAX_VALID_DAYS};
use openssl::asn1::Asn1Time;
use openssl::x509::X509;
use rustdds::DomainParticipantBuilder;

use crate::peers::Participant;

pub const ENABLE_ENV: &str = "ROS_SECURITY_ENABLE";
pub const KEYSTORE_ENV: &str = "ROS_SECURITY_KEYSTORE";
pub const STRATEGY_ENV: &str = "ROS_SECURITY_STRATEGY";
pub const ENCLAVE_OVERRIDE_ENV: &str = "ROS_SECURITY_ENCLAVE_OVERRIDE";

#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{what}: {reason}")]
    Crypto { what: String, reason: String },
    #[error("{what}: {reason}")]
    Invalid { what: String, reason: String },
    #[error("DDS Security refuses {path}: {reason}")]
    Refused { path: PathBuf, reason: String },
    #[error("no node of the platoon has the enclave `{enclave}` (enclaves: {})", policy::ROLES.iter().map(|r| format!("{}{}", policy::ENCLAVE_PREFIX, r.node)).collect::<Vec<_>>().join(", "))]
    UnknownEnclave { enclave: String },
    #[error("{ENABLE_ENV}=true but {KEYSTORE_ENV} is not set")]
    NoKeystore,
    #[error("{var}=`{value}`: expected {expected}")]
    BadVariable { var: &'static str, value: String, expected: &'static str },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    Enforce,
    Permissive,
}

/// One node's enclave in a keystore.
#[derive(Debug, Clone)]
pub struct Enclave {
    pub keystore: PathBuf,
    /// `/platoon/sim_node`.
    pub name: String,
    pub dir: PathBuf,
}

/// What the environment asks of a node named `node` given `--enclave` (`arg_enclave`):
/// `None` when security is off.
pub fn from_env(node: &str, arg_enclave: Option<&str>) -> Result<Option<(Enclave, Strategy)>, SecurityError> {
    let var = |name| std::env::var(name).ok().filter(|v| !v.trim().is_empty());
    match var(ENABLE_ENV).as_deref().map(str::trim) {
        None | Some("false") => return Ok(None),
        Some("true") => {}
        Some(other) => return Err(SecurityError::BadVariable { var: ENABLE_ENV, value: other.into(), expected: "true or false" }),
    }
    let strategy = match var(STRATEGY_ENV).as_deref().map(str::trim) {
        None | Some("Permissive") => Strategy::Permissive,
        Some("Enforce") => Strategy::Enforce,
        Some(other) => return Err(SecurityError::BadVariable { var: STRATEGY_ENV, value: other.into(), expected: "Enforce or Permissive" }),
    };
    let keystore = PathBuf::from(var(KEYSTORE_ENV).ok_or(SecurityError::NoKeystore)?);
    let name = var(ENCLAVE_OVERRIDE_ENV).or_else(|| arg_enclave.map(str::to_owned)).unwrap_or_else(|| format!("{}{node}", policy::ENCLAVE_PREFIX));
    Ok(Some((Keystore::open(keystore).enclave(&name), strategy)))
}

/// Whether this process runs with DDS Security on (`ROS_SECURITY_ENABLE=true`).
pub fn enabled() -> bool {
    std::env::var(ENABLE_ENV).is_ok_and(|v| v.trim() == "true")
}

/// Sets ROS 2's security variables for this process and every process it starts:
/// `keystore`, enforced. Call before any thread starts.
pub fn export(keystore: &Path) {
    std::env::set_var(ENABLE_ENV, "true");
    std::env::set_var(STRATEGY_ENV, "Enforce");
    std::env::set_var(KEYSTORE_ENV, keystore);
    std::env::remove_var(ENCLAVE_OVERRIDE_ENV);
}

/// The participants of a domain that speak DDS Security, as an unsecured participant there
/// discovers them. Under DDS Security each one starts a handshake with every secured
/// participant; RustDDS 0.15.1 keeps one handshake message at a time per participant
/// (RELIABILITY.md, "Handshakes that stall"), so one that cannot complete (another CA's
/// identity) can stall a run's own handshakes for good: a run looks for such participants
/// before it takes a domain. The secured participants refuse this one at once (it has no
/// identity), so it starts no handshake of its own.
pub struct SecuredParticipants {
    participant: rustdds::DomainParticipant,
    listener: rustdds::DomainParticipantStatusListener,
    seen: std::collections::BTreeSet<Participant>,
}

impl SecuredParticipants {
    /// Starts watching `domain` on the `networks` given (`None`: every interface).
    pub fn watch(domain: u16, networks: Option<Vec<std::net::IpAddr>>) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        let mut builder = DomainParticipantBuilder::new(domain);
        if let Some(addrs) = networks {
            builder = builder.with_only_networks(addrs);
        }
        let participant = builder.build().with_context(|| format!("cannot create a DDS participant to look for secured participants in domain {domain}"))?;
        let listener = participant.status_listener();
        Ok(Self { participant, listener, seen: Default::default() })
    }

    /// The secured participants discovered so far, less those that left and `except`.
    pub fn found(&mut self, except: &[Participant]) -> Vec<Participant> {
        use rustdds::dds::statusevents::{DomainParticipantStatusEvent as Event, StatusEvented as _};
        while let Some(event) = self.listener.try_recv_status() {
            match event {
                Event::ParticipantDiscovered { dpd } if dpd.supports_security => {
                    self.seen.insert(Participant::of_guid(dpd.guid));
                }
                Event::ParticipantLost { id, .. } => {
                    self.seen.remove(&Participant::of_prefix(id.as_ref()));
                }
                _ => {}
            }
        }
        let own = Participant::of_guid(rustdds::RTPSEntity::guid(&self.participant));
        self.seen.iter().copied().filter(|p| *p != own && !except.contains(p)).collect()
    }
}

fn certificate(path: &Path) -> Result<X509, SecurityError> {
    let pem = std::fs::read(path).map_err(|e| SecurityError::Io { path: path.to_owned(), reason: e.to_string() })?;
    X509::from_pem(&pem).map_err(|e| SecurityError::Refused { path: path.to_owned(), reason: format!("not a PEM certificate ({e})") })
}

impl Enclave {
    /// Whether the enclave's files are all there.
    pub fn exists(&self) -> bool {
        ENCLAVE_FILES.iter().all(|f| self.dir.join(f).is_file())
    }

    /// What RustDDS checks and what it leaves out: every file present, the certificate
    /// signed by the identity CA and valid now, governance and permissions signed by the
    /// permissions CA.
    pub fn check(&self) -> Result<(), SecurityError> {
        for f in ENCLAVE_FILES {
            let path = self.dir.join(f);
            if !path.is_file() {
                return Err(SecurityError::Refused {
                    path,
                    reason: format!(
                        "missing: no enclave {} in {} (make it with `platoon security create-enclave {} {}`)",
                        self.name,
                        self.keystore.display(),
                        self.keystore.display(),
                        self.name
                    ),
                });
            }
        }
        let cert_path = self.dir.join("cert.pem");
        let cert = certificate(&cert_path)?;
        let identity_ca = certificate(&self.dir.join("identity_ca.cert.pem"))?;
        let signed_by_ca = identity_ca.public_key().and_then(|k| cert.verify(&k)).unwrap_or(false);
        if !signed_by_ca {
            return Err(SecurityError::Refused {
                path: cert_path,
                reason: "the certificate is not signed by identity_ca.cert.pem (a certificate of another CA?)".into(),
            });
        }
        let now = Asn1Time::days_from_now(0).map_err(|e| SecurityError::Crypto { what: "time".into(), reason: e.to_string() })?;
        if cert.not_after() < now {
            return Err(SecurityError::Refused { path: cert_path, reason: format!("the certificate expired on {}", cert.not_after()) });
        }
        if cert.not_before() > now {
            return Err(SecurityError::Refused { path: cert_path, reason: format!("the certificate is not valid before {}", cert.not_before()) });
        }
        let permissions_ca = certificate(&self.dir.join("permissions_ca.cert.pem"))?;
        for document in ["governance.p7s", "permissions.p7s"] {
            keystore::smime_verify(&self.dir.join(document), &permissions_ca)?;
        }
        Ok(())
    }

    /// `builder` with RustDDS's built-in plugins on this enclave's files.
    pub fn configure(&self, builder: DomainParticipantBuilder) -> DomainParticipantBuilder {
        // The key files are unencrypted, as `ros2 security` writes them.
        builder.builtin_security(rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(&self.dir, String::new()))
    }
}
