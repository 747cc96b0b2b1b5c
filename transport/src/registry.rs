//! Who may push segments: the learner's registry of actors, and the checks that
//! need it (protocol version at `Register`; known actor, N, policy version per
//! segment).
//!
//! The registry hands out actor ids and holds what `Register` answers (run config,
//! observation spec, T). It is also a [`SegmentGate`], so the gRPC and the
//! shared-memory ingest refuse the same segments.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use descrl_proto::v1::{
    AckCode, ConfigFormat, ObsSpec, RegisterRequest, RegisterResponse, Segment,
};
use descrl_proto::PROTOCOL_VERSION;

use crate::ingest::{Rejection, SegmentGate};

/// Why `Register` failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RegisterError {
    #[error(
        "protocol version mismatch: the actor speaks descrl.v1 protocol version {actor}, \
         this learner speaks version {learner}; run matching builds"
    )]
    ProtocolMismatch { actor: u32, learner: u32 },
    #[error("num_envs: the actor asks for {got} envs; this learner accepts 1..={max}")]
    NumEnvs { got: u32, max: u32 },
    #[error("{field}: {len} bytes; at most {MAX_NAME_BYTES} are allowed")]
    TooLong { field: &'static str, len: usize },
    #[error(
        "this learner has its {max} actors registered and none idle for {expiry_s} s \
         (learner.max_actors, learner.actor_expiry_s): try again later"
    )]
    TooManyActors { max: usize, expiry_s: u64 },
}

impl RegisterError {
    /// The label of `descrl_register_refused_total`.
    pub fn kind(&self) -> &'static str {
        match self {
            RegisterError::ProtocolMismatch { .. } => "protocol_version",
            RegisterError::NumEnvs { .. } => "num_envs",
            RegisterError::TooLong { .. } => "too_long",
            RegisterError::TooManyActors { .. } => "too_many_actors",
        }
    }
}

/// Longest `actor_name`, `host` and `build` a `Register` may carry.
pub const MAX_NAME_BYTES: usize = 256;

impl From<RegisterError> for tonic::Status {
    fn from(e: RegisterError) -> Self {
        match e {
            RegisterError::ProtocolMismatch { .. } => {
                tonic::Status::failed_precondition(e.to_string())
            }
            RegisterError::NumEnvs { .. } | RegisterError::TooLong { .. } => {
                tonic::Status::invalid_argument(e.to_string())
            }
            RegisterError::TooManyActors { .. } => tonic::Status::resource_exhausted(e.to_string()),
        }
    }
}

/// What `Register` hands every actor.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    /// The run config, as the learner validated it.
    pub run_config: String,
    pub config_format: ConfigFormat,
    /// The observation spec segments are checked against (wire form).
    pub obs_spec: ObsSpec,
    /// T.
    pub segment_steps: u32,
    /// Largest N an actor may step.
    pub max_envs: u32,
    /// N given to an actor that registers with `num_envs` 0 (the run config's); 0:
    /// such a request is refused.
    pub default_envs: u32,
    /// Prefix of this run's iceoryx2 service names.
    pub shm_prefix: String,
    /// Segments more than this many versions behind are dropped as stale.
    pub max_policy_lag: Option<u64>,
}

/// A registered actor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActorInfo {
    pub name: String,
    pub host: String,
    pub num_envs: u32,
    /// The registration's secret, handed out once in `RegisterResponse`.
    pub session_key: String,
    /// The address `Register` came from (None: not over a socket).
    pub peer: Option<IpAddr>,
    /// When it registered or last sent a segment.
    pub last_seen: Instant,
    /// gRPC streams it holds open now.
    pub streams: usize,
}

/// How many actors a learner keeps, and for how long.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegistryLimits {
    /// Registered actors at most (`learner.max_actors`).
    pub max_actors: usize,
    /// An actor with no open stream and no segment for this long may be forgotten
    /// to make room (`learner.actor_expiry_s`).
    pub expiry: Duration,
    /// Streams one actor may hold open at once (`learner.max_streams_per_actor`).
    pub max_streams_per_actor: usize,
}

impl Default for RegistryLimits {
    fn default() -> Self {
        RegistryLimits {
            max_actors: 64,
            expiry: Duration::from_secs(300),
            max_streams_per_actor: 4,
        }
    }
}

/// Why a gRPC stream's learner session was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionRefusal {
    /// The call named no session (`x-descrl-actor-id`, `x-descrl-session`).
    NoSession,
    /// The actor id is not registered (or was forgotten).
    UnregisteredActor,
    /// The session key is not the one this actor id was given.
    WrongSession,
    /// The call comes from another host than the actor registered from.
    WrongHost,
    /// The actor holds `learner.max_streams_per_actor` streams open already.
    TooManyStreams,
}

impl SessionRefusal {
    pub fn as_str(self) -> &'static str {
        match self {
            SessionRefusal::NoSession => "no_session",
            SessionRefusal::UnregisteredActor => "unregistered_actor",
            SessionRefusal::WrongSession => "wrong_session",
            SessionRefusal::WrongHost => "wrong_host",
            SessionRefusal::TooManyStreams => "too_many_streams",
        }
    }
}

impl std::fmt::Display for SessionRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SessionRefusal::NoSession => "no learner session: PushSegments and WatchWeights carry the actor id and session key Register gave (metadata x-descrl-actor-id, x-descrl-session)",
            SessionRefusal::UnregisteredActor => "this actor id is not registered: call Register first",
            SessionRefusal::WrongSession => "wrong session key for this actor id: it belongs to another registration",
            SessionRefusal::WrongHost => "this actor id registered from another host",
            SessionRefusal::TooManyStreams => "this actor holds learner.max_streams_per_actor streams open already",
        })
    }
}

/// The learner's actors and its newest policy version.
#[derive(Debug)]
pub struct Registry {
    info: RunInfo,
    limits: RegistryLimits,
    actors: Mutex<HashMap<u64, ActorInfo>>,
    next_id: AtomicU64,
    policy_version: AtomicU64,
}

impl Registry {
    pub fn new(info: RunInfo) -> Self {
        Registry::with_limits(info, RegistryLimits::default())
    }

    pub fn with_limits(info: RunInfo, limits: RegistryLimits) -> Self {
        Registry {
            info,
            limits,
            actors: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(first_actor_id()),
            policy_version: AtomicU64::new(0),
        }
    }

    pub fn info(&self) -> &RunInfo {
        &self.info
    }

    /// Checks the protocol version and N, and gives the actor its id and session key.
    pub fn register(&self, req: &RegisterRequest) -> Result<RegisterResponse, RegisterError> {
        self.register_from(req, None)
    }

    /// [`Registry::register`] for a call from `peer`: the actor's later streams must
    /// come from the same address.
    pub fn register_from(
        &self,
        req: &RegisterRequest,
        peer: Option<IpAddr>,
    ) -> Result<RegisterResponse, RegisterError> {
        if req.protocol_version != PROTOCOL_VERSION {
            return Err(RegisterError::ProtocolMismatch {
                actor: req.protocol_version,
                learner: PROTOCOL_VERSION,
            });
        }
        for (field, s) in [
            ("actor_name", &req.actor_name),
            ("host", &req.host),
            ("build", &req.build),
        ] {
            if s.len() > MAX_NAME_BYTES {
                return Err(RegisterError::TooLong {
                    field,
                    len: s.len(),
                });
            }
        }
        let num_envs = if req.num_envs == 0 {
            self.info.default_envs
        } else {
            req.num_envs
        };
        if num_envs == 0 || num_envs > self.info.max_envs {
            return Err(RegisterError::NumEnvs {
                got: req.num_envs,
                max: self.info.max_envs,
            });
        }
        let mut actors = self.lock();
        if actors.len() >= self.limits.max_actors {
            // Make room: forget the actors that went quiet.
            let expiry = self.limits.expiry;
            let before = actors.len();
            actors.retain(|_, a| a.streams > 0 || a.last_seen.elapsed() < expiry);
            let expired = before - actors.len();
            if expired > 0 {
                metrics::counter!("descrl_actors_expired_total").increment(expired as u64);
                tracing::info!(expired, "forgot actors idle for learner.actor_expiry_s");
            }
            if actors.len() >= self.limits.max_actors {
                return Err(RegisterError::TooManyActors {
                    max: self.limits.max_actors,
                    expiry_s: expiry.as_secs(),
                });
            }
        }
        let actor_id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let actor = ActorInfo {
            name: req.actor_name.clone(),
            host: req.host.clone(),
            num_envs,
            session_key: descrl_security::random_hex(16),
            peer,
            last_seen: Instant::now(),
            streams: 0,
        };
        let session_key = actor.session_key.clone();
        tracing::info!(actor_id, name = %actor.name, host = %actor.host, num_envs = actor.num_envs, "actor registered");
        actors.insert(actor_id, actor);
        drop(actors);
        Ok(RegisterResponse {
            actor_id,
            run_config: self.info.run_config.clone(),
            config_format: self.info.config_format as i32,
            obs_spec: Some(self.info.obs_spec.clone()),
            protocol_version: PROTOCOL_VERSION,
            segment_steps: self.info.segment_steps,
            policy_version: self.policy_version(),
            shm_prefix: self.info.shm_prefix.clone(),
            num_envs,
            session_key,
        })
    }

    /// Whether a call naming `session` (actor id, key) from `peer` speaks for that
    /// registered actor.
    pub fn check_session(
        &self,
        session: Option<(u64, String)>,
        peer: Option<IpAddr>,
    ) -> Result<u64, SessionRefusal> {
        let (id, key) = session.ok_or(SessionRefusal::NoSession)?;
        let actors = self.lock();
        let actor = actors.get(&id).ok_or(SessionRefusal::UnregisteredActor)?;
        if !descrl_security::constant_time_eq(actor.session_key.as_bytes(), key.as_bytes()) {
            return Err(SessionRefusal::WrongSession);
        }
        match (actor.peer, peer) {
            (Some(a), Some(b)) if a != b => Err(SessionRefusal::WrongHost),
            _ => Ok(id),
        }
    }

    /// Counts a stream `id` opens (until the guard drops); refused past
    /// `max_streams_per_actor`.
    pub fn open_stream(self: &Arc<Self>, id: u64) -> Result<StreamGuard, SessionRefusal> {
        let mut actors = self.lock();
        let actor = actors
            .get_mut(&id)
            .ok_or(SessionRefusal::UnregisteredActor)?;
        if actor.streams >= self.limits.max_streams_per_actor {
            return Err(SessionRefusal::TooManyStreams);
        }
        actor.streams += 1;
        Ok(StreamGuard {
            registry: self.clone(),
            id,
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<u64, ActorInfo>> {
        // A poisoned map is still a valid map: a panic elsewhere cannot leave a
        // half-inserted entry.
        self.actors.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The actor with this id, if registered.
    pub fn actor(&self, id: u64) -> Option<ActorInfo> {
        self.lock().get(&id).cloned()
    }

    /// Forgets an actor (it went away); its later segments are refused.
    pub fn remove(&self, id: u64) -> Option<ActorInfo> {
        self.lock().remove(&id)
    }

    /// Number of registered actors.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn policy_version(&self) -> u64 {
        self.policy_version.load(Ordering::Acquire)
    }

    /// Records a newly published policy version.
    pub fn set_policy_version(&self, v: u64) {
        self.policy_version.store(v, Ordering::Release);
    }
}

/// A stream an actor holds open; dropping it closes the count.
pub struct StreamGuard {
    registry: Arc<Registry>,
    id: u64,
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        if let Some(a) = self.registry.lock().get_mut(&self.id) {
            a.streams = a.streams.saturating_sub(1);
            a.last_seen = Instant::now();
        }
    }
}

/// Where this learner's actor ids start: from the clock, so that a restarted learner
/// never hands out an id an actor of the previous one still uses (that actor's
/// segments must be refused as unregistered, making it register again).
fn first_actor_id() -> u64 {
    let micros = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    // Below 2^53 (exact in JSON and f64 metrics labels), 4096 ids per start.
    ((micros % (1 << 40)) << 12) + 1
}

impl SegmentGate for Registry {
    fn check(&self, seg: &Segment) -> Result<(), Rejection> {
        let ctx = format!("segment {} from actor {}", seg.segment_id, seg.actor_id);
        let seen = self.lock().get_mut(&seg.actor_id).map(|a| {
            a.last_seen = Instant::now();
            a.clone()
        });
        let Some(actor) = seen else {
            return Err(Rejection::invalid(
                "unregistered_actor",
                format!(
                    "{ctx}: actor_id: {} is not registered; call Register first",
                    seg.actor_id
                ),
            ));
        };
        // A labels-only segment carries the late labels that came in together: one
        // step of up to all the actor's envs.
        let fits = if seg.labels_only {
            seg.num_envs <= actor.num_envs
        } else {
            seg.num_envs == actor.num_envs
        };
        if !fits {
            let expected = if seg.labels_only {
                format!("at most {} (as registered, labels only)", actor.num_envs)
            } else {
                format!("{} (as registered)", actor.num_envs)
            };
            return Err(Rejection::invalid(
                "num_envs",
                format!("{ctx}: num_envs: expected {expected}, got {}", seg.num_envs),
            ));
        }
        let current = self.policy_version();
        if seg.policy_version > current {
            return Err(Rejection::invalid(
                "future_version",
                format!(
                "{ctx}: policy_version: expected at most {current} (the learner's newest), got {}",
                seg.policy_version
            ),
            ));
        }
        // A labels-only segment is never stale: L_CE is supervised (an observation and
        // its description), whatever policy acted; a slow teacher's labels are by
        // nature many versions late.
        if let Some(lag) = self.info.max_policy_lag.filter(|_| !seg.labels_only) {
            if current - seg.policy_version > lag {
                return Err(Rejection {
                    code: AckCode::Stale,
                    kind: "stale",
                    reason: format!(
                        "{ctx}: policy_version: {} is {} versions behind {current}; max_policy_lag is {lag}",
                        seg.policy_version,
                        current - seg.policy_version
                    ),
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn info() -> RunInfo {
        RunInfo {
            run_config: "seed = 1".into(),
            config_format: ConfigFormat::Toml,
            obs_spec: ObsSpec::default(),
            segment_steps: 4,
            max_envs: 8,
            default_envs: 0,
            shm_prefix: "descrl/test".into(),
            max_policy_lag: Some(2),
        }
    }

    fn req(version: u32, envs: u32) -> RegisterRequest {
        RegisterRequest {
            protocol_version: version,
            actor_name: "a".into(),
            num_envs: envs,
            ..Default::default()
        }
    }

    #[test]
    fn a_session_speaks_for_its_registration_only() {
        let r = Registry::new(info());
        let here: IpAddr = "10.0.0.5".parse().unwrap();
        let a = r
            .register_from(&req(PROTOCOL_VERSION, 2), Some(here))
            .unwrap();
        let b = r
            .register_from(&req(PROTOCOL_VERSION, 2), Some(here))
            .unwrap();
        assert_eq!(a.session_key.len(), 32);
        assert_ne!(a.session_key, b.session_key);
        let ok = r.check_session(Some((a.actor_id, a.session_key.clone())), Some(here));
        assert_eq!(ok, Ok(a.actor_id));
        use SessionRefusal::*;
        assert_eq!(r.check_session(None, Some(here)), Err(NoSession));
        // b's key does not speak for a.
        let stolen = Some((a.actor_id, b.session_key.clone()));
        assert_eq!(r.check_session(stolen, Some(here)), Err(WrongSession));
        let elsewhere = Some("10.0.0.6".parse().unwrap());
        let moved = Some((a.actor_id, a.session_key.clone()));
        assert_eq!(r.check_session(moved, elsewhere), Err(WrongHost));
        r.remove(a.actor_id);
        let gone = Some((a.actor_id, a.session_key.clone()));
        assert_eq!(r.check_session(gone, Some(here)), Err(UnregisteredActor));
        // Names longer than the cap are refused, the field named.
        let mut long = req(PROTOCOL_VERSION, 2);
        long.actor_name = "x".repeat(MAX_NAME_BYTES + 1);
        let e = r.register(&long).unwrap_err().to_string();
        assert!(e.contains("actor_name") && e.contains("256"), "{e}");
    }

    #[test]
    fn the_actor_cap_forgets_idle_actors_first_and_refuses_when_none_is() {
        let limits = RegistryLimits {
            max_actors: 2,
            expiry: Duration::from_secs(3600),
            max_streams_per_actor: 2,
        };
        let r = Arc::new(Registry::with_limits(info(), limits));
        let a = r.register(&req(PROTOCOL_VERSION, 2)).unwrap();
        r.register(&req(PROTOCOL_VERSION, 2)).unwrap();
        let e = r.register(&req(PROTOCOL_VERSION, 2)).unwrap_err();
        assert_eq!(e.kind(), "too_many_actors");
        assert!(e.to_string().contains("learner.max_actors"), "{e}");
        assert_eq!(r.len(), 2);
        // Streams per actor are capped, and given back when they end.
        let s1 = r.open_stream(a.actor_id).unwrap();
        let _s2 = r.open_stream(a.actor_id).unwrap();
        assert_eq!(
            r.open_stream(a.actor_id).err(),
            Some(SessionRefusal::TooManyStreams)
        );
        drop(s1);
        let _s3 = r.open_stream(a.actor_id).unwrap();
        // With a zero expiry the idle actor makes room; the one holding streams stays.
        let r2 = Arc::new(Registry::with_limits(
            info(),
            RegistryLimits {
                expiry: Duration::ZERO,
                ..limits
            },
        ));
        let busy = r2.register(&req(PROTOCOL_VERSION, 2)).unwrap();
        let idle = r2.register(&req(PROTOCOL_VERSION, 2)).unwrap();
        let _held = r2.open_stream(busy.actor_id).unwrap();
        let new = r2.register(&req(PROTOCOL_VERSION, 2)).unwrap();
        assert!(r2.actor(busy.actor_id).is_some() && r2.actor(new.actor_id).is_some());
        assert!(r2.actor(idle.actor_id).is_none());
    }

    #[test]
    fn protocol_mismatch_names_both_versions() {
        let r = Registry::new(info());
        let e = r.register(&req(PROTOCOL_VERSION + 1, 2)).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("version {}", PROTOCOL_VERSION + 1)),
            "{msg}"
        );
        assert!(
            msg.contains(&format!("speaks version {PROTOCOL_VERSION}")),
            "{msg}"
        );
        assert_eq!(
            tonic::Status::from(e).code(),
            tonic::Code::FailedPrecondition
        );
        assert!(r.is_empty());
    }

    #[test]
    fn gate_checks_actor_envs_and_versions() {
        let r = Registry::new(info());
        let resp = r.register(&req(PROTOCOL_VERSION, 2)).unwrap();
        assert_eq!(resp.segment_steps, 4);
        let mut seg = Segment {
            actor_id: resp.actor_id,
            num_envs: 2,
            ..Default::default()
        };
        assert!(r.check(&seg).is_ok());
        seg.policy_version = 1;
        let e = r.check(&seg).unwrap_err();
        assert!(e.reason.contains("expected at most 0"), "{}", e.reason);
        r.set_policy_version(5);
        let e = r.check(&seg).unwrap_err();
        assert_eq!(e.code, AckCode::Stale);
        seg.policy_version = 3;
        assert!(r.check(&seg).is_ok());
        seg.num_envs = 3;
        assert!(r.check(&seg).unwrap_err().reason.contains("num_envs"));
        // Late labels travel in labels-only segments of up to the registered envs.
        seg.labels_only = true;
        let e = r.check(&seg).unwrap_err();
        assert!(e.reason.contains("at most 2"), "{}", e.reason);
        seg.num_envs = 1;
        assert!(r.check(&seg).is_ok());
        // However many versions late: the labels of a slow teacher still count.
        seg.policy_version = 0;
        r.set_policy_version(50);
        assert!(r.check(&seg).is_ok());
        seg.labels_only = false;
        seg.num_envs = 2;
        assert_eq!(r.check(&seg).unwrap_err().code, AckCode::Stale);
        seg.labels_only = true;
        seg.actor_id = 99;
        assert!(r.check(&seg).unwrap_err().reason.contains("not registered"));
    }
}
