//! The publisher's zenoh session: opened at start, or, in client mode, in the background with
//! back-off while the router is unreachable, so that the pipeline never waits for the network.
//! Once open, zenoh itself reconnects after a router restart; [`Link`] says which state the
//! session is in for the status line.

use super::tasks::{image_task, mesh_task, pose_task, query_task, status_task};
use super::*;
use std::sync::OnceLock;

/// The first wait before another attempt to open the session, and the longest.
const RETRY_FIRST: Duration = Duration::from_millis(500);
const RETRY_MAX: Duration = Duration::from_secs(10);

/// What the session declared and the tasks that send; withdrawn at `finish`.
pub(super) struct Declared {
    pub(super) token: zenoh::liveliness::LivelinessToken,
    pub(super) senders: Vec<tokio::task::JoinHandle<()>>,
    pub(super) query_task: tokio::task::JoinHandle<()>,
    /// The ROS 2 node's and publishers' liveliness tokens.
    pub(super) ros2_tokens: Vec<zenoh::liveliness::LivelinessToken>,
}

/// The session once open, and how the attempts to open it went.
#[derive(Default)]
pub(super) struct Link {
    pub(super) session: OnceLock<zenoh::Session>,
    pub(super) declared: Mutex<Option<Declared>>,
    pub(super) client: bool,
    pub(super) attempts: AtomicU64,
    pub(super) last_error: Mutex<String>,
    pub(super) connector: Mutex<Option<tokio::task::JoinHandle<()>>>,
}

/// True when the configuration's mode is `client` (it needs a router to publish at all).
pub(super) fn is_client(cfg: &zenoh::Config) -> bool {
    cfg.get_json("mode").is_ok_and(|m| m.trim().trim_matches('"') == "client")
}

/// Opens the session, declares the liveliness token and the queryable, and starts the sending
/// tasks on the current runtime.
async fn open_declared(shared: &Arc<Shared>, zcfg: zenoh::Config, source: &str) -> Result<Opened, NetError> {
    let keys = &shared.keys;
    let session =
        zenoh::open(zcfg).await.map_err(|e| NetError::Open { context: source.into(), reason: e.to_string() })?;
    let token = session
        .liveliness()
        .declare_token(keys.alive())
        .await
        .map_err(|e| NetError::Declare { what: keys.alive(), reason: e.to_string() })?;
    let queryable = session
        .declare_queryable(keys.mesh_all())
        .await
        .map_err(|e| NetError::Declare { what: format!("queryable {}", keys.mesh_all()), reason: e.to_string() })?;
    let mut senders = vec![
        tokio::spawn(mesh_task(Arc::clone(shared), session.clone())),
        tokio::spawn(pose_task(Arc::clone(shared), session.clone())),
        tokio::spawn(status_task(Arc::clone(shared), session.clone())),
    ];
    if shared.images {
        senders.push(tokio::spawn(image_task(Arc::clone(shared), session.clone())));
    }
    let (ros2_tokens, ros2_tasks) = super::ros2::start(shared, &session).await?;
    senders.extend(ros2_tasks);
    let query_task = tokio::spawn(query_task(Arc::clone(shared), queryable));
    Ok(Opened { session, declared: Declared { token, senders, query_task, ros2_tokens } })
}

/// An open session with its declarations, before it is installed in the [`Link`].
pub(super) struct Opened {
    session: zenoh::Session,
    declared: Declared,
}

impl Link {
    /// Keeps an open session and what it declared.
    pub(super) fn install(&self, open: Opened, device: &str, source: &str) {
        let Opened { session, declared } = open;
        tracing::info!(device = %device, zenoh = %source, zid = %session.zid(), "publishing on endo/{device}/**");
        *lock(&self.declared) = Some(declared);
        let _ = self.session.set(session);
    }

    /// The session when it is open.
    pub(super) fn session(&self) -> Option<&zenoh::Session> {
        self.session.get()
    }
}

/// Opens the session now; fails with the configuration named (a port in use, a bad
/// certificate).
pub(super) fn open_now(
    runtime: &tokio::runtime::Runtime,
    shared: &Arc<Shared>,
    zcfg: zenoh::Config,
    source: &str,
) -> Result<Opened, NetError> {
    runtime.block_on(open_declared(shared, zcfg, source))
}

/// Tries to open the session in the background until it opens, waiting 0.5 s after the first
/// failure and doubling up to 10 s; every failure is counted and the last one kept for the
/// status line.
pub(super) async fn connect_in_background(
    shared: Arc<Shared>,
    link: Arc<Link>,
    zcfg: zenoh::Config,
    source: String,
    device: String,
) {
    let mut wait = RETRY_FIRST;
    loop {
        if shared.closing.load(Relaxed) {
            return;
        }
        match open_declared(&shared, zcfg.clone(), &source).await {
            Ok(open) => {
                link.install(open, &device, &source);
                return;
            }
            Err(e) => {
                let n = link.attempts.fetch_add(1, Relaxed) + 1;
                *lock(&link.last_error) = e.to_string();
                if n == 1 || n.is_power_of_two() {
                    tracing::warn!(
                        attempt = n,
                        retry_in_s = wait.as_secs_f64(),
                        "no router: {e}; the pipeline runs and publishing starts when the router is reachable"
                    );
                }
            }
        }
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(RETRY_MAX);
    }
}
