//! `hdmi certs`: a certificate authority and a node certificate for a cluster's TLS (the
//! coordinator's zenoh listener, gRPC API and dashboard), made here with rcgen so that no
//! openssl is needed. Agents and API clients trust `ca.pem`; the coordinator serves with
//! `node.pem` and `node.key`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// `hdmi certs`.
#[derive(Args)]
pub struct CertsArgs {
    /// Folder for ca.pem, ca.key, node.pem, node.key (created; existing files are never
    /// overwritten).
    #[arg(long)]
    out: PathBuf,
    /// A DNS name or IP address the coordinator is reached by (repeat; localhost and 127.0.0.1
    /// are always included).
    #[arg(long = "host")]
    hosts: Vec<String>,
    /// Days the certificates are valid.
    #[arg(long, default_value_t = 365)]
    days: u32,
}

/// The PEM texts of one generated set.
pub struct CertificateSet {
    /// The CA's certificate: what clients trust.
    pub ca_pem: String,
    /// The CA's private key (keep it offline to sign more nodes later).
    pub ca_key: String,
    /// The node's certificate, signed by the CA, for `hosts`.
    pub node_pem: String,
    /// The node's private key.
    pub node_key: String,
}

/// A CA and a server certificate for `hosts` (plus localhost and 127.0.0.1), valid `days`.
pub fn generate(hosts: &[String], days: u32) -> Result<CertificateSet> {
    if days == 0 {
        bail!("--days must be at least 1");
    }
    let now = time::OffsetDateTime::now_utc();
    let until = now + time::Duration::days(i64::from(days));
    let validity = |p: &mut CertificateParams| {
        p.not_before = now - time::Duration::hours(1);
        p.not_after = until;
    };

    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.distinguished_name.push(DnType::CommonName, "hdmi cluster CA");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    validity(&mut ca);
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca, &ca_key);

    let mut names: Vec<String> = vec!["localhost".into(), "127.0.0.1".into()];
    for h in hosts {
        let h = h.trim();
        if h.is_empty() {
            bail!("--host must not be empty");
        }
        if !names.iter().any(|n| n == h) {
            names.push(h.to_owned());
        }
    }
    let mut node = CertificateParams::new(names.clone())
        .with_context(|| format!("invalid host name among {names:?}"))?;
    node.distinguished_name.push(DnType::CommonName, names.last().cloned().unwrap_or_default());
    node.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
    node.extended_key_usages =
        vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    validity(&mut node);
    let node_key = KeyPair::generate()?;
    let node_cert = node.signed_by(&node_key, &issuer)?;
    Ok(CertificateSet {
        ca_pem: ca_cert.pem(),
        ca_key: ca_key.serialize_pem(),
        node_pem: node_cert.pem(),
        node_key: node_key.serialize_pem(),
    })
}

/// Writes `text` to a new file (never over an existing one), private keys readable by the owner
/// only.
fn write_new(path: &Path, text: &str, private: bool) -> Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(if private { 0o600 } else { 0o644 })
        .open(path)
        .with_context(|| format!("cannot create {}", path.display()))?;
    f.write_all(text.as_bytes()).with_context(|| format!("cannot write {}", path.display()))
}

/// `hdmi certs`.
pub fn run(args: CertsArgs) -> Result<()> {
    let files = ["ca.pem", "ca.key", "node.pem", "node.key", hdmi_shared::auth::AGENT_KEY_FILE]
        .map(|f| args.out.join(f));
    if let Some(existing) = files.iter().find(|f| f.exists()) {
        bail!(
            "{} exists: choose another --out (certificates are never overwritten)",
            existing.display()
        );
    }
    let set = generate(&args.hosts, args.days)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let [ca_pem, ca_key, node_pem, node_key, agent_key] = &files;
    write_new(ca_pem, &set.ca_pem, false)?;
    write_new(ca_key, &set.ca_key, true)?;
    write_new(node_pem, &set.node_pem, false)?;
    write_new(node_key, &set.node_key, true)?;
    let key = hdmi_shared::auth::Secret::random().context("cannot read /dev/urandom")?;
    write_new(agent_key, &format!("{}\n", key.hex()), true)?;
    println!(
        "CA:   {} (give it to agents: --zenoh-ca; to API clients: --api-ca)",
        ca_pem.display()
    );
    println!(
        "node: {} and {} (the coordinator: --zenoh-cert/--zenoh-key, --api-cert/--api-key)",
        node_pem.display(),
        node_key.display()
    );
    println!(
        "agent key: {} (the coordinator and every agent: --agent-key-file)",
        agent_key.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_node_certificate_is_signed_by_the_ca_for_every_host() {
        let set = generate(&["node7.cluster".into(), "10.0.0.5".into()], 30).unwrap();
        for pem in [&set.ca_pem, &set.node_pem] {
            assert!(pem.starts_with("-----BEGIN CERTIFICATE-----"), "{pem}");
        }
        assert!(set.node_key.contains("PRIVATE KEY"));
        // An independent reader: openssl verifies the chain and lists the names.
        let dir = tempfile::tempdir().unwrap();
        let (ca, node) = (dir.path().join("ca.pem"), dir.path().join("node.pem"));
        std::fs::write(&ca, &set.ca_pem).unwrap();
        std::fs::write(&node, &set.node_pem).unwrap();
        let verify = std::process::Command::new("openssl")
            .args(["verify", "-CAfile"])
            .args([&ca, &node])
            .output()
            .unwrap();
        assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stderr));
        let text = std::process::Command::new("openssl")
            .args(["x509", "-noout", "-text", "-in"])
            .arg(&node)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&text.stdout);
        for want in
            ["DNS:node7.cluster", "IP Address:10.0.0.5", "DNS:localhost", "IP Address:127.0.0.1"]
        {
            assert!(text.contains(want), "missing {want} in\n{text}");
        }
        assert!(generate(&["".into()], 30).is_err());
        assert!(generate(&[], 0).is_err());
    }

    #[test]
    fn existing_certificates_are_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let args = || CertsArgs { out: dir.path().to_path_buf(), hosts: vec![], days: 1 };
        run(args()).unwrap();
        let before = std::fs::read(dir.path().join("ca.key")).unwrap();
        let e = run(args()).unwrap_err().to_string();
        assert!(e.contains("ca.pem exists"), "{e}");
        assert_eq!(std::fs::read(dir.path().join("ca.key")).unwrap(), before);
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.path().join("node.key")).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600);
    }
}
