//! An SROS2 keystore: one CA (identity and permissions), the domain governance, and an
//! enclave per node with its certificate, key and signed permissions.
//!
//! ```text
//! KEYSTORE/public/{ca,identity_ca,permissions_ca}.cert.pem
//! KEYSTORE/private/{ca,identity_ca,permissions_ca}.key.pem      (mode 0600, directory 0700)
//! KEYSTORE/enclaves/governance.{xml,p7s}
//! KEYSTORE/enclaves/platoon/sim_node/{cert.pem, key.pem, identity_ca.cert.pem,
//!     permissions_ca.cert.pem, governance.p7s, permissions.xml, permissions.p7s}
//! ```
//! Written with OpenSSL (the library RustDDS's security itself links), as `ros2 security`
//! writes it: EC P-256 keys, S/MIME signed documents.

use std::fs;
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use openssl::asn1::{Asn1Integer, Asn1Time};
use openssl::bn::{BigNum, MsbOption};
use openssl::ec::{EcGroup, EcKey};
use openssl::hash::MessageDigest;
use openssl::nid::Nid;
use openssl::pkcs7::{Pkcs7, Pkcs7Flags};
use openssl::pkey::{PKey, Private};
use openssl::stack::Stack;
use openssl::x509::extension::{BasicConstraints, KeyUsage};
use openssl::x509::store::X509StoreBuilder;
use openssl::x509::{X509Name, X509};

use super::policy::Role;
use super::{Enclave, SecurityError};

/// Files of an enclave, the names rmw_dds_common gives them (and RustDDS reads).
pub const ENCLAVE_FILES: &[&str] = &["cert.pem", "key.pem", "identity_ca.cert.pem", "permissions_ca.cert.pem", "governance.p7s", "permissions.p7s"];

/// Lifetime of the CA and of an enclave's certificate and grant unless told [days].
pub const DEFAULT_VALID_DAYS: u32 = 3650;
/// Longest lifetime accepted [days].
pub const MAX_VALID_DAYS: u32 = 36500;
/// Certificates start this long before they are made, so that a peer whose clock is a
/// little behind does not refuse them as not yet valid [s].
const BACKDATE_S: i64 = 3600;

/// SROS2's default governance, but for two kinds of protection: no unauthenticated
/// participant; discovery, liveliness and every topic's submessages encrypted (the
/// serialized payload within them); and every RTPS message encrypted whole, not only signed
/// as in SROS2, because RustDDS announces topics (name and type) outside the secured
/// discovery. The payload is not protected apart (`data_protection_kind` NONE): with it,
/// RustDDS 0.15.1 delivers no sample at all.
const GOVERNANCE_XML: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains>
        <id_range><min>0</min><max>232</max></id_range>
      </domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>ENCRYPT</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>NONE</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
"#;

/// A keystore on disk.
#[derive(Debug, Clone)]
pub struct Keystore {
    pub root: PathBuf,
}

fn ssl(what: impl Into<String>) -> impl FnOnce(openssl::error::ErrorStack) -> SecurityError {
    let what = what.into();
    move |e| SecurityError::Crypto { what, reason: e.to_string() }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SecurityError + '_ {
    move |e| SecurityError::Io { path: path.to_owned(), reason: e.to_string() }
}

fn private_dir(path: &Path) -> Result<(), SecurityError> {
    fs::DirBuilder::new().recursive(true).mode(0o700).create(path).map_err(io(path))
}

/// Writes `data` to a new file (never through an existing one or a link) with `mode`.
fn write_new(path: &Path, data: &[u8], mode: u32) -> Result<(), SecurityError> {
    let mut f = fs::OpenOptions::new().write(true).create_new(true).mode(mode).open(path).map_err(io(path))?;
    f.write_all(data).map_err(io(path))
}

fn read(path: &Path) -> Result<Vec<u8>, SecurityError> {
    fs::read(path).map_err(io(path))
}

fn new_key() -> Result<PKey<Private>, SecurityError> {
    let group = EcGroup::from_curve_name(Nid::X9_62_PRIME256V1).map_err(ssl("P-256 curve"))?;
    PKey::from_ec_key(EcKey::generate(&group).map_err(ssl("EC key"))?).map_err(ssl("EC key"))
}

fn common_name(cn: &str) -> Result<X509Name, SecurityError> {
    let mut name = X509Name::builder().map_err(ssl("name"))?;
    name.append_entry_by_nid(Nid::COMMONNAME, cn).map_err(ssl(format!("common name `{cn}`")))?;
    Ok(name.build())
}

fn serial() -> Result<Asn1Integer, SecurityError> {
    let mut bn = BigNum::new().map_err(ssl("serial"))?;
    bn.rand(127, MsbOption::MAYBE_ZERO, false).map_err(ssl("serial"))?;
    bn.to_asn1_integer().map_err(ssl("serial"))
}

/// Validity window [Unix s] of something made now for `days`.
fn window(days: u32) -> Result<(i64, i64), SecurityError> {
    if days > MAX_VALID_DAYS {
        return Err(SecurityError::Invalid { what: "valid days".into(), reason: format!("{days} is out of range [0, {MAX_VALID_DAYS}]") });
    }
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() as i64);
    Ok((now - BACKDATE_S, now + i64::from(days) * 86_400))
}

fn certificate(subject: &X509Name, key: &PKey<Private>, issuer: Option<(&X509, &PKey<Private>)>, (from, to): (i64, i64)) -> Result<X509, SecurityError> {
    let what = "certificate";
    let mut b = X509::builder().map_err(ssl(what))?;
    b.set_version(2).map_err(ssl(what))?;
    let serial = serial()?;
    b.set_serial_number(&serial).map_err(ssl(what))?;
    b.set_subject_name(subject).map_err(ssl(what))?;
    b.set_pubkey(key).map_err(ssl(what))?;
    let (from, to) = (Asn1Time::from_unix(from).map_err(ssl(what))?, Asn1Time::from_unix(to).map_err(ssl(what))?);
    b.set_not_before(&from).map_err(ssl(what))?;
    b.set_not_after(&to).map_err(ssl(what))?;
    let signer = match issuer {
        None => {
            b.set_issuer_name(subject).map_err(ssl(what))?;
            b.append_extension(BasicConstraints::new().critical().ca().build().map_err(ssl(what))?).map_err(ssl(what))?;
            // digitalSignature too: the CA itself signs the governance and permissions.
            let usage = KeyUsage::new().critical().key_cert_sign().crl_sign().digital_signature().build().map_err(ssl(what))?;
            b.append_extension(usage).map_err(ssl(what))?;
            key
        }
        Some((ca, ca_key)) => {
            b.set_issuer_name(ca.subject_name()).map_err(ssl(what))?;
            b.append_extension(BasicConstraints::new().critical().build().map_err(ssl(what))?).map_err(ssl(what))?;
            b.append_extension(KeyUsage::new().critical().digital_signature().build().map_err(ssl(what))?).map_err(ssl(what))?;
            ca_key
        }
    };
    b.sign(signer, MessageDigest::sha256()).map_err(ssl(what))?;
    Ok(b.build())
}

/// `document` signed by the CA as `openssl smime -sign -text` signs it.
fn smime_sign(document: &str, ca: &X509, ca_key: &PKey<Private>) -> Result<Vec<u8>, SecurityError> {
    let flags = Pkcs7Flags::DETACHED | Pkcs7Flags::TEXT;
    let no_more: Stack<X509> = Stack::new().map_err(ssl("signature"))?;
    let signed = Pkcs7::sign(ca, ca_key, &no_more, document.as_bytes(), flags).map_err(ssl("signature"))?;
    signed.to_smime(document.as_bytes(), flags).map_err(ssl("signature"))
}

/// The document an S/MIME file carries, if `ca` signed it.
pub(super) fn smime_verify(path: &Path, ca: &X509) -> Result<String, SecurityError> {
    let text = read(path)?;
    let refused = |reason: String| SecurityError::Refused { path: path.to_owned(), reason };
    let (signed, content) = Pkcs7::from_smime(&text).map_err(|e| refused(format!("not an S/MIME signed document ({e})")))?;
    let mut store = X509StoreBuilder::new().map_err(ssl("store"))?;
    store.add_cert(ca.clone()).map_err(ssl("store"))?;
    let store = store.build();
    let no_more: Stack<X509> = Stack::new().map_err(ssl("store"))?;
    let mut out = Vec::new();
    signed
        .verify(&no_more, &store, content.as_deref(), Some(&mut out), Pkcs7Flags::TEXT)
        .map_err(|e| refused(format!("its signature does not verify against the permissions CA: altered, or signed by another CA ({e})")))?;
    String::from_utf8(out).map_err(|_| refused("the signed document is not UTF-8".into()))
}

impl Keystore {
    pub fn open(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    fn ca_cert_path(&self) -> PathBuf {
        self.root.join("public/ca.cert.pem")
    }

    fn ca_key_path(&self) -> PathBuf {
        self.root.join("private/ca.key.pem")
    }

    fn governance_path(&self) -> PathBuf {
        self.root.join("enclaves/governance.p7s")
    }

    /// The enclave `name` (`/platoon/sim_node`), whether it exists or not.
    pub fn enclave(&self, name: &str) -> Enclave {
        Enclave { keystore: self.root.clone(), name: name.to_owned(), dir: self.root.join("enclaves").join(name.trim_start_matches('/')) }
    }

    /// The enclaves of every node `platoon run` starts ([`super::policy::RUN_NODES`]).
    pub fn run_enclaves(&self) -> Vec<Enclave> {
        super::policy::RUN_NODES.iter().map(|n| self.enclave(&format!("{}{n}", super::policy::ENCLAVE_PREFIX))).collect()
    }

    /// Makes a new keystore in `root` (which must not exist or be empty): a CA valid for
    /// `days` and the signed governance.
    pub fn create(root: impl Into<PathBuf>, days: u32) -> Result<Self, SecurityError> {
        let this = Self::open(root);
        if fs::read_dir(&this.root).is_ok_and(|mut d| d.next().is_some()) {
            return Err(SecurityError::Invalid {
                what: this.root.display().to_string(),
                reason: "exists and is not empty: a keystore is made in a new directory".into(),
            });
        }
        private_dir(&this.root)?;
        for d in ["public", "private", "enclaves"] {
            private_dir(&this.root.join(d))?;
        }
        let key = new_key()?;
        let ca = certificate(&common_name("platoon keystore CA")?, &key, None, window(days)?)?;
        let ca_pem = ca.to_pem().map_err(ssl("CA"))?;
        let key_pem = key.private_key_to_pem_pkcs8().map_err(ssl("CA key"))?;
        // One CA in both roles, as `ros2 security create-keystore` makes it.
        for role in ["ca", "identity_ca", "permissions_ca"] {
            write_new(&this.root.join(format!("public/{role}.cert.pem")), &ca_pem, 0o644)?;
            write_new(&this.root.join(format!("private/{role}.key.pem")), &key_pem, 0o600)?;
        }
        write_new(&this.root.join("enclaves/governance.xml"), GOVERNANCE_XML.as_bytes(), 0o644)?;
        write_new(&this.governance_path(), &smime_sign(GOVERNANCE_XML, &ca, &key)?, 0o644)?;
        Ok(this)
    }

    fn ca(&self) -> Result<(X509, PKey<Private>), SecurityError> {
        let cert_path = self.ca_cert_path();
        let key_path = self.ca_key_path();
        let cert = super::certificate(&cert_path)?;
        let key = PKey::private_key_from_pem(&read(&key_path)?).map_err(|e| SecurityError::Refused { path: key_path, reason: e.to_string() })?;
        Ok((cert, key))
    }

    /// Makes the enclave of one platoon node (`/platoon/<node>`), with a certificate and a
    /// grant valid for `days` (0: expired from the moment it is made) and permissions for
    /// the node's topics in `namespace`.
    pub fn create_enclave(&self, enclave: &str, namespace: &str, days: u32) -> Result<PathBuf, SecurityError> {
        let role = Role::of_enclave(enclave).ok_or_else(|| SecurityError::UnknownEnclave { enclave: enclave.into() })?;
        let (ca, ca_key) = self.ca()?;
        let dir = self.enclave(enclave).dir;
        if dir.exists() {
            return Err(SecurityError::Invalid { what: dir.display().to_string(), reason: "exists already".into() });
        }
        private_dir(&dir)?;
        let (from, to) = window(days)?;
        let key = new_key()?;
        let cert = certificate(&common_name(enclave)?, &key, Some((&ca, &ca_key)), (from, to))?;
        let permissions = permissions_xml(enclave, role, namespace, (from, to));
        let ca_pem = ca.to_pem().map_err(ssl("CA"))?;
        write_new(&dir.join("cert.pem"), &cert.to_pem().map_err(ssl("certificate"))?, 0o644)?;
        write_new(&dir.join("key.pem"), &key.private_key_to_pem_pkcs8().map_err(ssl("key"))?, 0o600)?;
        write_new(&dir.join("identity_ca.cert.pem"), &ca_pem, 0o644)?;
        write_new(&dir.join("permissions_ca.cert.pem"), &ca_pem, 0o644)?;
        write_new(&dir.join("governance.p7s"), &read(&self.governance_path())?, 0o644)?;
        write_new(&dir.join("permissions.xml"), permissions.as_bytes(), 0o644)?;
        write_new(&dir.join("permissions.p7s"), &smime_sign(&permissions, &ca, &ca_key)?, 0o644)?;
        Ok(dir)
    }

    /// The enclaves of every node `platoon run` starts ([`super::policy::RUN_NODES`]), in
    /// `namespace`.
    pub fn create_run_enclaves(&self, namespace: &str, days: u32) -> Result<Vec<PathBuf>, SecurityError> {
        self.run_enclaves().iter().map(|e| self.create_enclave(&e.name, namespace, days)).collect()
    }
}

/// A grant's time (`2026-12-19T22:57:26`, UTC) of a Unix time [s].
fn xml_time(unix_s: i64) -> String {
    chrono::DateTime::from_timestamp(unix_s, 0).unwrap_or_default().format("%Y-%m-%dT%H:%M:%S").to_string()
}

fn permissions_xml(enclave: &str, role: &Role, namespace: &str, (from, to): (i64, i64)) -> String {
    let (publish, subscribe) = role.grants(namespace);
    let topics = |list: &[String]| list.iter().map(|t| format!("          <topic>{t}</topic>\n")).collect::<String>();
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-Security/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="{enclave}">
      <subject_name>CN={enclave}</subject_name>
      <validity>
        <not_before>{}</not_before>
        <not_after>{}</not_after>
      </validity>
      <allow_rule>
        <domains>
          <id_range><min>0</min><max>232</max></id_range>
        </domains>
        <publish>
          <topics>
{}          </topics>
        </publish>
        <subscribe>
          <topics>
{}          </topics>
        </subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"#,
        xml_time(from),
        xml_time(to),
        topics(&publish),
        topics(&subscribe)
    )
}
