//! Who may talk to a DescRL service.
//!
//! Every gRPC service (the learner, the teacher, `descrl-sim serve`) and every client
//! of one takes the same [`SecurityArgs`]:
//!
//! - **TLS** (rustls): a server serves its certificate (`--tls-cert`, `--tls-key`);
//!   with `--tls-client-ca` it also asks every client for a certificate signed by
//!   that CA (mutual TLS). A client trusts the CA of `--tls-ca` and, with a
//!   certificate and key of its own (`--tls-cert`, `--tls-key`), presents them. A
//!   client uses TLS for `https://` addresses.
//! - **A per-run bearer token**: every call carries `authorization: Bearer <token>`
//!   and the server's [`ServerAuth`] interceptor refuses a call without it or with
//!   another one as `UNAUTHENTICATED`, counted in
//!   `descrl_auth_refused_total{service, reason}`, before the method runs (so it
//!   changes nothing).
//! - **Secrets never on the command line** (which other users of the host can read
//!   in `/proc`): the token comes from a file (`--token-file`, or `DESCRL_TOKEN_FILE`)
//!   or from the environment (`DESCRL_TOKEN`); the flags name files only.
//! - **Plaintext on loopback only**: [`Security::check_bind`] refuses to serve
//!   plaintext on a non-loopback address unless `--allow-plaintext` says so, and
//!   warns whenever it serves plaintext.
//!
//! [`self_signed`] writes a CA, a server and a client certificate and a token for tests
//! and small clusters (`descrl-learner certs`).

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};
use tonic::{Request, Status};

/// Environment variable that may hold the token itself.
pub const TOKEN_ENV: &str = "DESCRL_TOKEN";
/// Shortest token accepted (characters).
pub const MIN_TOKEN_LEN: usize = 16;
/// Longest token accepted (characters).
pub const MAX_TOKEN_LEN: usize = 4096;
/// Metadata key of the actor id a learner session is bound to.
pub const ACTOR_ID_KEY: &str = "x-descrl-actor-id";
/// Metadata key of the session key `Register` handed out.
pub const SESSION_KEY: &str = "x-descrl-session";

/// What went wrong setting security up; each names the flag or file and what is
/// allowed.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    #[error("{what} `{path}`: {reason}")]
    File {
        what: &'static str,
        path: PathBuf,
        reason: String,
    },
    #[error("{0}")]
    Config(String),
    #[error("TLS: {0}")]
    Tls(String),
}

type Result<T> = std::result::Result<T, SecurityError>;

/// The flags every service and client shares (`#[command(flatten)]`). Each may also
/// come from its environment variable.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SecurityArgs {
    /// File holding this run's bearer token (one line, at least 16 characters; or the
    /// token itself in DESCRL_TOKEN). Servers refuse calls without it; clients send it.
    #[arg(long, env = "DESCRL_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// PEM certificate: a server's (TLS on), or a client's for mutual TLS.
    #[arg(
        long,
        env = "DESCRL_TLS_CERT",
        value_name = "FILE",
        requires = "tls_key"
    )]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(
        long,
        env = "DESCRL_TLS_KEY",
        value_name = "FILE",
        requires = "tls_cert"
    )]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate a client trusts servers by (needed for https:// addresses).
    #[arg(long, env = "DESCRL_TLS_CA", value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// PEM CA certificate a server checks client certificates against: every client
    /// must present one it signed (mutual TLS).
    #[arg(long, env = "DESCRL_TLS_CLIENT_CA", value_name = "FILE")]
    pub tls_client_ca: Option<PathBuf>,
    /// Serve plaintext gRPC on a non-loopback address (refused without this flag:
    /// anyone on the network could read and send everything).
    #[arg(long)]
    pub allow_plaintext: bool,
}

/// A bearer token, compared in constant time.
#[derive(Clone)]
pub struct Token(Arc<str>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(<hidden>)")
    }
}

impl Token {
    /// Checks the token's form: 16..=4096 visible ASCII characters.
    pub fn new(s: &str, source: &str) -> Result<Token> {
        let t = s.trim();
        if t.len() < MIN_TOKEN_LEN || t.len() > MAX_TOKEN_LEN {
            return Err(SecurityError::Config(format!(
                "token from {source}: {} characters; allowed: {MIN_TOKEN_LEN} to {MAX_TOKEN_LEN}",
                t.len()
            )));
        }
        if !t.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(SecurityError::Config(format!(
                "token from {source}: only visible ASCII characters (no spaces) are allowed"
            )));
        }
        Ok(Token(t.into()))
    }

    /// A fresh random token (32 bytes, hex).
    pub fn random() -> Token {
        Token(random_hex(32).into())
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    fn matches(&self, given: &[u8]) -> bool {
        constant_time_eq(self.0.as_bytes(), given)
    }
}

/// Whether `a == b`, in time that depends on their lengths only.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `n` random bytes from the thread's CSPRNG, as hex.
pub fn random_hex(n: usize) -> String {
    use rand::RngCore;
    let mut bytes = vec![0u8; n];
    rand::rng().fill_bytes(&mut bytes);
    bytes.iter().fold(String::with_capacity(2 * n), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// PEM certificate and key.
#[derive(Clone)]
struct Pem {
    cert: Vec<u8>,
    key: Vec<u8>,
}

/// Security as the flags and files said, read and checked.
#[derive(Clone, Default)]
pub struct Security {
    token: Option<Token>,
    identity: Option<Pem>,
    ca: Option<Vec<u8>>,
    client_ca: Option<Vec<u8>>,
    allow_plaintext: bool,
}

impl std::fmt::Debug for Security {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Security")
            .field("token", &self.token.is_some())
            .field("certificate", &self.identity.is_some())
            .field("ca", &self.ca.is_some())
            .field("client_ca", &self.client_ca.is_some())
            .field("allow_plaintext", &self.allow_plaintext)
            .finish()
    }
}

fn read(what: &'static str, path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| SecurityError::File {
        what,
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

fn read_pem(what: &'static str, path: &Path) -> Result<Vec<u8>> {
    let bytes = read(what, path)?;
    if !String::from_utf8_lossy(&bytes).contains("-----BEGIN ") {
        return Err(SecurityError::File {
            what,
            path: path.to_path_buf(),
            reason: "not PEM (no `-----BEGIN` line)".into(),
        });
    }
    Ok(bytes)
}

impl Security {
    /// No TLS, no token: plaintext on loopback (what tests and one-host runs use).
    pub fn none() -> Security {
        Security::default()
    }

    /// Reads the files the flags (or their environment variables) name, and the
    /// token from `DESCRL_TOKEN` when no file is given.
    pub fn from_args(args: &SecurityArgs) -> Result<Security> {
        let token = match (&args.token_file, std::env::var(TOKEN_ENV)) {
            (Some(path), _) => {
                let bytes = read("token file", path)?;
                warn_if_readable_by_others(path);
                let text = String::from_utf8(bytes).map_err(|_| SecurityError::File {
                    what: "token file",
                    path: path.clone(),
                    reason: "not UTF-8 text".into(),
                })?;
                Some(Token::new(&text, &format!("`{}`", path.display()))?)
            }
            (None, Ok(v)) if !v.is_empty() => Some(Token::new(&v, TOKEN_ENV)?),
            _ => None,
        };
        let identity = match (&args.tls_cert, &args.tls_key) {
            (Some(c), Some(k)) => {
                let key = read_pem("TLS key (--tls-key)", k)?;
                warn_if_readable_by_others(k);
                Some(Pem {
                    cert: read_pem("TLS certificate (--tls-cert)", c)?,
                    key,
                })
            }
            (None, None) => None,
            _ => {
                return Err(SecurityError::Config(
                    "--tls-cert and --tls-key go together (both or neither)".into(),
                ))
            }
        };
        let ca = match &args.tls_ca {
            Some(p) => Some(read_pem("CA certificate (--tls-ca)", p)?),
            None => None,
        };
        let client_ca = match &args.tls_client_ca {
            Some(p) => Some(read_pem("client CA certificate (--tls-client-ca)", p)?),
            None => None,
        };
        Ok(Security {
            token,
            identity,
            ca,
            client_ca,
            allow_plaintext: args.allow_plaintext,
        })
    }

    /// The same, with `token` as the token (tests, and callers that make one).
    pub fn with_token(mut self, token: Token) -> Security {
        self.token = Some(token);
        self
    }

    pub fn token(&self) -> Option<&Token> {
        self.token.as_ref()
    }

    /// Whether a server with this security serves TLS.
    pub fn serves_tls(&self) -> bool {
        self.identity.is_some()
    }

    /// Whether a server with this security asks clients for certificates.
    pub fn mutual_tls(&self) -> bool {
        self.identity.is_some() && self.client_ca.is_some()
    }

    /// Whether a server with this security authenticates its callers (token or
    /// client certificates).
    pub fn authenticates(&self) -> bool {
        self.token.is_some() || self.mutual_tls()
    }

    /// A server's check before it binds `addr` for `service`: plaintext on a
    /// non-loopback address is refused unless `--allow-plaintext`; plaintext
    /// anywhere, or a service that lets anyone in, is warned about.
    pub fn check_bind(&self, service: &str, addr: SocketAddr) -> Result<()> {
        if !self.serves_tls() {
            if !addr.ip().is_loopback() {
                if !self.allow_plaintext {
                    return Err(SecurityError::Config(format!(
                        "{service}: refusing to serve plaintext gRPC on {addr}, which is not a \
                         loopback address: give --tls-cert and --tls-key (descrl-learner certs \
                         makes a set), or --allow-plaintext on a network you trust"
                    )));
                }
                tracing::warn!(%service, %addr, "serving plaintext gRPC on a non-loopback address (--allow-plaintext): anyone on the network can read and send everything");
            } else {
                tracing::warn!(%service, %addr, "serving plaintext gRPC on loopback (no --tls-cert): other users of this host can read and send everything");
            }
        }
        if !self.authenticates() && !addr.ip().is_loopback() {
            tracing::warn!(%service, %addr, "no token and no client certificates: anyone who reaches this address is let in (--token-file or DESCRL_TOKEN)");
        }
        Ok(())
    }

    /// The TLS config of a server, when it serves TLS.
    pub fn server_tls(&self) -> Option<ServerTlsConfig> {
        let id = self.identity.as_ref()?;
        let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(&id.cert, &id.key));
        if let Some(ca) = &self.client_ca {
            tls = tls.client_ca_root(Certificate::from_pem(ca));
        }
        Some(tls)
    }

    /// A server builder with TLS when configured (call [`Security::check_bind`]
    /// first).
    pub fn server_builder(&self) -> Result<tonic::transport::Server> {
        let builder = tonic::transport::Server::builder();
        match self.server_tls() {
            Some(tls) => builder
                .tls_config(tls)
                .map_err(|e| SecurityError::Tls(format!("{e} ({e:?})"))),
            None => Ok(builder),
        }
    }

    /// The interceptor a server puts in front of its service.
    pub fn server_auth(&self, service: &'static str) -> ServerAuth {
        ServerAuth {
            token: self.token.clone(),
            service,
            counts: Arc::default(),
        }
    }

    /// An endpoint for `url` (`http://` plaintext, `https://` TLS), TLS set up from
    /// the CA and (mutual TLS) the client certificate. The server name checked is the
    /// URL's host.
    pub fn endpoint(&self, url: &str) -> Result<Endpoint> {
        let endpoint = Endpoint::from_shared(url.to_string())
            .map_err(|e| SecurityError::Config(format!("`{url}` is not an address: {e}")))?;
        if url.starts_with("https://") {
            let mut tls = ClientTlsConfig::new();
            match &self.ca {
                Some(ca) => tls = tls.ca_certificate(Certificate::from_pem(ca)),
                None => {
                    return Err(SecurityError::Config(format!(
                    "{url}: an https:// address needs the CA to trust (--tls-ca or DESCRL_TLS_CA)"
                )))
                }
            }
            if let Some(id) = &self.identity {
                tls = tls.identity(Identity::from_pem(&id.cert, &id.key));
            }
            let host = endpoint.uri().host().unwrap_or_default();
            tls = tls.domain_name(host.trim_start_matches('[').trim_end_matches(']'));
            endpoint
                .tls_config(tls)
                .map_err(|e| SecurityError::Tls(format!("{url}: {e} ({e:?})")))
        } else {
            if self.token.is_some() && !is_loopback_url(&endpoint) {
                tracing::warn!(%url, "sending the run's token over plaintext gRPC (use https:// and --tls-ca)");
            }
            Ok(endpoint)
        }
    }

    /// The interceptor a client puts on its channel: the token, and none of a
    /// learner session yet.
    pub fn client_auth(&self) -> ClientAuth {
        ClientAuth {
            bearer: self.token.as_ref().map(|t| {
                format!("Bearer {}", t.as_str())
                    .parse()
                    .expect("a checked token is valid metadata")
            }),
            session: None,
        }
    }
}

fn is_loopback_url(endpoint: &Endpoint) -> bool {
    match endpoint.uri().host() {
        Some("localhost") => true,
        Some(h) => h
            .trim_start_matches('[')
            .trim_end_matches(']')
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback()),
        None => false,
    }
}

fn warn_if_readable_by_others(path: &Path) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if let Ok(m) = std::fs::metadata(path) {
            if m.permissions().mode() & 0o077 != 0 {
                tracing::warn!(path = %path.display(), mode = format!("{:o}", m.permissions().mode() & 0o777), "a secret file that other users can read: chmod 600 it");
            }
        }
    }
}

/// Why a call was refused before its method ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Refusal {
    /// No `authorization` metadata.
    NoToken,
    /// `authorization` is not `Bearer <token>`.
    Malformed,
    /// Another token.
    WrongToken,
}

impl Refusal {
    pub const ALL: [Refusal; 3] = [Refusal::NoToken, Refusal::Malformed, Refusal::WrongToken];

    pub fn as_str(self) -> &'static str {
        match self {
            Refusal::NoToken => "no_token",
            Refusal::Malformed => "malformed_token",
            Refusal::WrongToken => "wrong_token",
        }
    }
}

/// The server's interceptor: a call without this run's bearer token is refused as
/// `UNAUTHENTICATED`, counted, and never reaches the service. Without a token
/// configured it lets every call through.
#[derive(Clone)]
pub struct ServerAuth {
    token: Option<Token>,
    service: &'static str,
    counts: Arc<[AtomicU64; 3]>,
}

impl ServerAuth {
    /// Calls refused for `reason` so far (also in `descrl_auth_refused_total`).
    pub fn refused(&self, reason: Refusal) -> u64 {
        self.counts[reason as usize].load(Ordering::Relaxed)
    }

    fn check(&self, req: &Request<()>) -> std::result::Result<(), Refusal> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        let Some(value) = req.metadata().get("authorization") else {
            return Err(Refusal::NoToken);
        };
        let Some(given) = value.as_bytes().strip_prefix(b"Bearer ") else {
            return Err(Refusal::Malformed);
        };
        if token.matches(given) {
            Ok(())
        } else {
            Err(Refusal::WrongToken)
        }
    }
}

impl Interceptor for ServerAuth {
    fn call(&mut self, req: Request<()>) -> std::result::Result<Request<()>, Status> {
        match self.check(&req) {
            Ok(()) => Ok(req),
            Err(reason) => {
                self.counts[reason as usize].fetch_add(1, Ordering::Relaxed);
                metrics::counter!("descrl_auth_refused_total", "service" => self.service, "reason" => reason.as_str())
                    .increment(1);
                let peer = req
                    .remote_addr()
                    .map(|a| a.to_string())
                    .unwrap_or_else(|| "?".into());
                tracing::warn!(service = self.service, %peer, reason = reason.as_str(), "call refused: not authenticated");
                Err(Status::unauthenticated(match reason {
                    Refusal::NoToken => "no bearer token: this service needs the run's token (authorization: Bearer <token>; --token-file or DESCRL_TOKEN)",
                    Refusal::Malformed => "the authorization metadata is not `Bearer <token>`",
                    Refusal::WrongToken => "wrong bearer token: not this run's token",
                }))
            }
        }
    }
}

/// The client's interceptor: adds the run's token and, once an actor registered, its
/// learner session (actor id and session key).
#[derive(Clone, Default)]
pub struct ClientAuth {
    bearer: Option<MetadataValue<Ascii>>,
    session: Option<(MetadataValue<Ascii>, MetadataValue<Ascii>)>,
}

impl ClientAuth {
    /// The same, also naming the learner session `Register` gave `actor_id`.
    pub fn with_session(mut self, actor_id: u64, session_key: &str) -> Result<ClientAuth> {
        let key = session_key.parse().map_err(|_| {
            SecurityError::Config("the learner's session key is not valid metadata".into())
        })?;
        self.session = Some((
            actor_id
                .to_string()
                .parse()
                .expect("digits are valid metadata"),
            key,
        ));
        Ok(self)
    }
}

impl Interceptor for ClientAuth {
    fn call(&mut self, mut req: Request<()>) -> std::result::Result<Request<()>, Status> {
        let md = req.metadata_mut();
        if let Some(b) = &self.bearer {
            md.insert("authorization", b.clone());
        }
        if let Some((id, key)) = &self.session {
            md.insert(ACTOR_ID_KEY, id.clone());
            md.insert(SESSION_KEY, key.clone());
        }
        Ok(req)
    }
}

/// A channel with a client's [`ClientAuth`] on every call.
pub type AuthChannel =
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, ClientAuth>;

/// The learner session a call names in its metadata, if any: (actor id, session key).
pub fn session_of<T>(req: &Request<T>) -> Option<(u64, String)> {
    let md = req.metadata();
    let id = md.get(ACTOR_ID_KEY)?.to_str().ok()?.parse().ok()?;
    let key = md.get(SESSION_KEY)?.to_str().ok()?.to_string();
    Some((id, key))
}

/// What [`self_signed`] wrote.
#[derive(Debug, Clone)]
pub struct SelfSigned {
    pub ca: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
    pub client_cert: PathBuf,
    pub client_key: PathBuf,
    pub token: PathBuf,
}

/// Writes into `dir` a CA (`ca.pem`), a server certificate for `hosts` (DNS names or
/// IP addresses; `localhost` and 127.0.0.1 always) signed by it (`server.pem`,
/// `server.key`), a client certificate for mutual TLS (`client.pem`, `client.key`)
/// and a random token (`token`), valid for `days`. Keys and token are written mode
/// 0600. Refuses to overwrite any of them.
pub fn self_signed(dir: &Path, hosts: &[String], days: u32) -> Result<SelfSigned> {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
        KeyPair, KeyUsagePurpose,
    };
    let tls = |e: rcgen::Error| SecurityError::Tls(e.to_string());
    let out = SelfSigned {
        ca: dir.join("ca.pem"),
        server_cert: dir.join("server.pem"),
        server_key: dir.join("server.key"),
        client_cert: dir.join("client.pem"),
        client_key: dir.join("client.key"),
        token: dir.join("token"),
    };
    let all = [
        &out.ca,
        &out.server_cert,
        &out.server_key,
        &out.client_cert,
        &out.client_key,
        &out.token,
    ];
    if let Some(p) = all.iter().find(|p| p.exists()) {
        return Err(SecurityError::File {
            what: "certificate set",
            path: p.to_path_buf(),
            reason: "exists; refusing to overwrite (use another directory)".into(),
        });
    }
    std::fs::create_dir_all(dir).map_err(|e| SecurityError::File {
        what: "certificate directory",
        path: dir.to_path_buf(),
        reason: e.to_string(),
    })?;
    let now = std::time::SystemTime::now();
    let not_before = rcgen::date_time_ymd(2024, 1, 1);
    let not_after = {
        let secs = now
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0)
            + u64::from(days) * 86_400;
        not_before + std::time::Duration::from_secs(secs.saturating_sub(1_704_067_200))
    };
    let ca_key = KeyPair::generate().map_err(tls)?;
    let mut ca = CertificateParams::new(Vec::<String>::new()).map_err(tls)?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, "DescRL run CA (self-signed)");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca.not_before = not_before;
    ca.not_after = not_after;
    let ca_cert = ca.self_signed(&ca_key).map_err(tls)?;
    let issuer = Issuer::new(ca, ca_key);
    let leaf = |names: Vec<String>, cn: &str, purpose: ExtendedKeyUsagePurpose| {
        let key = KeyPair::generate().map_err(tls)?;
        let mut p = CertificateParams::new(names).map_err(tls)?;
        p.distinguished_name.push(DnType::CommonName, cn);
        p.use_authority_key_identifier_extension = true;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![purpose];
        p.not_before = not_before;
        p.not_after = not_after;
        let cert = p.signed_by(&key, &issuer).map_err(tls)?;
        Ok::<_, SecurityError>((cert.pem(), key.serialize_pem()))
    };
    let mut names: Vec<String> = vec!["localhost".into(), "127.0.0.1".into()];
    for h in hosts {
        if !names.contains(h) {
            names.push(h.clone());
        }
    }
    let (server_pem, server_key) =
        leaf(names, "descrl server", ExtendedKeyUsagePurpose::ServerAuth)?;
    let (client_pem, client_key) = leaf(
        vec!["descrl-client".into()],
        "descrl client",
        ExtendedKeyUsagePurpose::ClientAuth,
    )?;
    let write = |path: &Path, bytes: &[u8], secret: bool| {
        let err = |e: std::io::Error| SecurityError::File {
            what: "certificate set",
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let mut opts = std::fs::OpenOptions::new();
        opts.write(true).create_new(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            opts.mode(if secret { 0o600 } else { 0o644 });
        }
        let mut f = opts.open(path).map_err(err)?;
        std::io::Write::write_all(&mut f, bytes).map_err(err)
    };
    write(&out.ca, ca_cert.pem().as_bytes(), false)?;
    write(&out.server_cert, server_pem.as_bytes(), false)?;
    write(&out.server_key, server_key.as_bytes(), true)?;
    write(&out.client_cert, client_pem.as_bytes(), false)?;
    write(&out.client_key, client_key.as_bytes(), true)?;
    write(
        &out.token,
        format!("{}\n", Token::random().as_str()).as_bytes(),
        true,
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bind(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }

    #[test]
    fn plaintext_is_refused_off_loopback_unless_allowed() {
        let plain = Security::none();
        plain.check_bind("learner", bind("127.0.0.1:1")).unwrap();
        plain.check_bind("learner", bind("[::1]:1")).unwrap();
        for addr in ["10.0.0.2:50051", "0.0.0.0:50051", "[::]:1"] {
            let e = plain
                .check_bind("learner", bind(addr))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("--tls-cert") && e.contains("--allow-plaintext"),
                "{e}"
            );
        }
        let allowed = Security {
            allow_plaintext: true,
            ..Security::none()
        };
        allowed.check_bind("learner", bind("0.0.0.0:1")).unwrap();
    }

    #[test]
    fn the_interceptor_refuses_missing_malformed_and_wrong_tokens_and_counts_them() {
        let token = Token::new("0123456789abcdef0123", "test").unwrap();
        let mut auth = Security::none()
            .with_token(token.clone())
            .server_auth("test");
        let call = |auth: &mut ServerAuth, header: Option<&str>| {
            let mut req = Request::new(());
            if let Some(h) = header {
                req.metadata_mut()
                    .insert("authorization", h.parse().unwrap());
            }
            auth.call(req).map(|_| ()).map_err(|s| s.code())
        };
        use tonic::Code::Unauthenticated;
        assert_eq!(call(&mut auth, None), Err(Unauthenticated));
        assert_eq!(call(&mut auth, Some("Basic abc")), Err(Unauthenticated));
        assert_eq!(
            call(&mut auth, Some("Bearer 0123456789abcdef0124")),
            Err(Unauthenticated)
        );
        assert_eq!(
            call(&mut auth, Some("Bearer 0123456789abcdef012")),
            Err(Unauthenticated)
        );
        assert_eq!(call(&mut auth, Some("Bearer 0123456789abcdef0123")), Ok(()));
        assert_eq!(auth.refused(Refusal::NoToken), 1);
        assert_eq!(auth.refused(Refusal::Malformed), 1);
        assert_eq!(auth.refused(Refusal::WrongToken), 2);
        // The client's interceptor sends what the server wants.
        let mut client = Security::none().with_token(token).client_auth();
        let req = client.call(Request::new(())).unwrap();
        assert!(auth.call(req).is_ok());
        // No token configured: everything passes.
        let mut open = Security::none().server_auth("test");
        assert!(call(&mut open, None).is_ok());
    }

    #[test]
    fn tokens_are_checked_for_length_and_characters() {
        assert!(Token::new("short", "t")
            .unwrap_err()
            .to_string()
            .contains("16"));
        assert!(Token::new("0123456789 abcdef012", "t").is_err());
        assert_eq!(
            Token::new(" 0123456789abcdef\n", "t").unwrap().as_str(),
            "0123456789abcdef"
        );
        assert_eq!(Token::random().as_str().len(), 64);
        assert!(!format!("{:?}", Token::random()).contains(Token::random().as_str()));
    }

    #[test]
    fn a_self_signed_set_is_written_once_with_private_files() {
        let dir = tempfile::tempdir().unwrap();
        let set = self_signed(dir.path(), &["10.1.0.2".into()], 30).unwrap();
        let args = SecurityArgs {
            token_file: Some(set.token.clone()),
            tls_cert: Some(set.server_cert.clone()),
            tls_key: Some(set.server_key.clone()),
            tls_ca: None,
            tls_client_ca: Some(set.ca.clone()),
            allow_plaintext: false,
        };
        let sec = Security::from_args(&args).unwrap();
        assert!(sec.serves_tls() && sec.mutual_tls() && sec.authenticates());
        assert!(sec.server_builder().is_ok());
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            for p in [&set.server_key, &set.client_key, &set.token] {
                let mode = std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
                assert_eq!(mode, 0o600, "{}", p.display());
            }
        }
        let again = self_signed(dir.path(), &[], 30).unwrap_err().to_string();
        assert!(again.contains("refusing to overwrite"), "{again}");
        // https without a CA is refused with the flag named.
        let e = Security::none()
            .endpoint("https://127.0.0.1:1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("--tls-ca"), "{e}");
        // A key file that is not PEM is named.
        std::fs::write(dir.path().join("bad.key"), "nope").unwrap();
        let e = Security::from_args(&SecurityArgs {
            tls_cert: Some(set.server_cert.clone()),
            tls_key: Some(dir.path().join("bad.key")),
            ..Default::default()
        })
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("bad.key") && e.contains("PEM"), "{e}");
    }
}
