//! HTTP (or HTTPS), the page's WebSocket, and the task each page gets.

use crate::state::{Changes, ChunkEntry};
use crate::{Shared, ViewerError, lock, unix_ns_now};
use axum::Router;
use axum::extract::State;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};
use bytes::{BufMut, Bytes, BytesMut};
use endo_map::ChunkId;
use futures_util::{SinkExt, StreamExt};
use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::rustls;

/// Chunks sent to one page before it looks at the poses and the status again.
const CHUNKS_PER_ROUND: usize = 16;
/// A ping when nothing else went out for this long, so that a dead page is noticed.
const PING: Duration = Duration::from_secs(2);
/// A TLS handshake that takes longer than this is dropped.
const HANDSHAKE: Duration = Duration::from_secs(5);

/// The TLS configuration from PEM files; errors name the key and the file.
pub(crate) fn tls_config(cert: &Path, key: &Path) -> Result<Arc<rustls::ServerConfig>, ViewerError> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::{CertificateDer, PrivateKeyDer};
    let certs: Vec<CertificateDer<'static>> =
        CertificateDer::pem_file_iter(cert).and_then(|it| it.collect::<Result<Vec<_>, _>>()).map_err(|e| {
            ViewerError::Tls { key: "viewer.tls_cert", file: cert.display().to_string(), reason: e.to_string() }
        })?;
    if certs.is_empty() {
        return Err(ViewerError::Tls {
            key: "viewer.tls_cert",
            file: cert.display().to_string(),
            reason: "no CERTIFICATE in it".into(),
        });
    }
    let private = PrivateKeyDer::from_pem_file(key).map_err(|e| ViewerError::Tls {
        key: "viewer.tls_key",
        file: key.display().to_string(),
        reason: e.to_string(),
    })?;
    // ring: the provider the rest of the build already links (zenoh's TLS); aws-lc-rs would
    // add a C and assembler build. Its key exchanges are the classical ones (X25519, P-256).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let cfg = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .and_then(|b| b.with_no_client_auth().with_single_cert(certs, private))
        .map_err(|e| ViewerError::Tls {
            key: "viewer.tls_key",
            file: key.display().to_string(),
            reason: e.to_string(),
        })?;
    let mut cfg = cfg;
    cfg.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(Arc::new(cfg))
}

/// TLS connections, handshaken on their own tasks so that a slow one never holds up others.
struct TlsListener {
    rx: tokio::sync::mpsc::Receiver<(tokio_rustls::server::TlsStream<tokio::net::TcpStream>, std::net::SocketAddr)>,
    local: std::net::SocketAddr,
}

impl axum::serve::Listener for TlsListener {
    type Io = tokio_rustls::server::TlsStream<tokio::net::TcpStream>;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(c) => c,
            // The acceptor stopped (the viewer is finishing): accept nothing more.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}

fn tls_listener(listener: TcpListener, cfg: Arc<rustls::ServerConfig>) -> std::io::Result<TlsListener> {
    let local = listener.local_addr()?;
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let acceptor = TlsAcceptor::from(cfg);
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = match listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!("viewer: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let _ = tcp.set_nodelay(true);
            let (acceptor, tx) = (acceptor.clone(), tx.clone());
            tokio::spawn(async move {
                match tokio::time::timeout(HANDSHAKE, acceptor.accept(tcp)).await {
                    Ok(Ok(tls)) => {
                        let _ = tx.send((tls, peer)).await;
                    }
                    Ok(Err(e)) => tracing::info!(%peer, "viewer: TLS handshake failed: {e}"),
                    Err(_) => tracing::info!(%peer, "viewer: TLS handshake timed out"),
                }
            });
        }
    });
    Ok(TlsListener { rx, local })
}

/// Serves until `stop`.
pub(crate) async fn serve(
    shared: Arc<Shared>,
    listener: TcpListener,
    tls: Option<Arc<rustls::ServerConfig>>,
    stop: Arc<tokio::sync::Notify>,
) {
    let app = Router::new().route("/ws", axum::routing::get(ws)).fallback(file).with_state(Arc::clone(&shared));
    let shutdown = async move { stop.notified().await };
    let result = match tls {
        Some(cfg) => match tls_listener(listener, cfg) {
            Ok(l) => axum::serve(l, app).with_graceful_shutdown(shutdown).await,
            Err(e) => Err(e),
        },
        None => {
            use axum::serve::ListenerExt;
            let l = listener.tap_io(|s| {
                let _ = s.set_nodelay(true);
            });
            axum::serve(l, app).with_graceful_shutdown(shutdown).await
        }
    };
    if let Err(e) = result {
        tracing::error!("viewer: server stopped: {e}");
    }
}

/// The page's policy: its own scripts and the import map (by hash), its own socket, images
/// from itself and the keyframes' blobs, the chunks' atlases fetched from the blobs the page
/// makes of them (three.js's GLTFLoader reads an embedded image through a `blob:` URL), never
/// framed by another site.
const CSP: &str = "default-src 'self'; script-src 'self' 'sha256-Yfqr4cbf+MX+WhaGrACxHEgnKrL69O/pvxC4OBexzww='; \
                   connect-src 'self' blob:; img-src 'self' blob:; style-src 'self' 'unsafe-inline'; frame-ancestors 'none'";

fn with_headers(mut r: Response, mime: &'static str) -> Response {
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(mime));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    r
}

/// `/healthz` and the embedded files.
async fn file(State(shared): State<Arc<Shared>>, uri: Uri) -> Response {
    shared.counters.http_requests.fetch_add(1, Relaxed);
    if uri.path() == "/favicon.ico" {
        return StatusCode::NO_CONTENT.into_response();
    }
    if uri.path() == "/healthz" {
        return with_headers((StatusCode::OK, shared.status_text()).into_response(), "application/json");
    }
    match crate::assets::find(uri.path()) {
        Some(a) => with_headers((StatusCode::OK, a.body).into_response(), a.mime),
        None => with_headers(
            (StatusCode::NOT_FOUND, format!("{} is not part of the viewer\n", uri.path())).into_response(),
            "text/plain; charset=utf-8",
        ),
    }
}

/// A page from another site must not read the video: the `Origin` of a browser's request
/// must be this server (`Host`). Clients that are not browsers send no `Origin`.
fn same_origin(headers: &HeaderMap) -> bool {
    let Some(origin) = headers.get(header::ORIGIN) else { return true };
    let (Ok(origin), Some(Ok(host))) = (origin.to_str(), headers.get(header::HOST).map(|h| h.to_str())) else {
        return false;
    };
    let rest = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://"));
    rest.is_some_and(|r| r.eq_ignore_ascii_case(host))
}

async fn ws(State(shared): State<Arc<Shared>>, headers: HeaderMap, upgrade: WebSocketUpgrade) -> Response {
    shared.counters.http_requests.fetch_add(1, Relaxed);
    if !same_origin(&headers) {
        shared.counters.refused_origin.fetch_add(1, Relaxed);
        tracing::warn!(origin = ?headers.get(header::ORIGIN), "viewer: refused a WebSocket from another site's page");
        return (StatusCode::FORBIDDEN, "the viewer's WebSocket serves its own page only\n").into_response();
    }
    if shared.closing.load(Relaxed) {
        return (StatusCode::SERVICE_UNAVAILABLE, "the appliance is stopping\n").into_response();
    }
    // Take a place now, so that two pages arriving together cannot both pass the check.
    let n = shared.clients.fetch_add(1, Relaxed);
    if n >= shared.max_clients {
        shared.clients.fetch_sub(1, Relaxed);
        shared.counters.refused_full.fetch_add(1, Relaxed);
        tracing::warn!(max = shared.max_clients, "viewer: refused a page: viewer.max_clients are connected");
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{} pages are connected, the most allowed\n", shared.max_clients),
        )
            .into_response();
    }
    shared.counters.accepted.fetch_add(1, Relaxed);
    let leave = Arc::clone(&shared);
    let guard = Leave(leave);
    upgrade.max_message_size(64 << 10).on_failed_upgrade(|_| ()).on_upgrade(move |socket| async move {
        let shared = Arc::clone(&guard.0);
        page(socket, shared).await;
        drop(guard);
    })
}

/// Gives the page's place back however its task ends.
struct Leave(Arc<Shared>);

impl Drop for Leave {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Relaxed);
    }
}

/// What one page has been sent.
#[derive(Default)]
struct View {
    sent: HashMap<ChunkId, u32>,
    chunk_cursor: u64,
    pose_cursor: u64,
    image_n: u64,
    status_n: u64,
}

/// A binary message: a little-endian u32 header length, the header (JSON), the payload.
fn binary(header: &serde_json::Value, payload: &[u8]) -> Message {
    let h = header.to_string();
    let mut b = BytesMut::with_capacity(4 + h.len() + payload.len());
    b.put_u32_le(h.len() as u32);
    b.put_slice(h.as_bytes());
    b.put_slice(payload);
    Message::Binary(b.freeze())
}

fn text(v: &serde_json::Value) -> Message {
    Message::Text(v.to_string().into())
}

/// `snapshot`: sent because the page joined (or resynced), not because the chunk changed.
fn chunk_message(id: ChunkId, e: &ChunkEntry, glb: &Bytes, snapshot: bool) -> Message {
    binary(
        &serde_json::json!({
            "type": "chunk",
            "id": id.to_string(),
            "version": e.version,
            "keyframe_id": e.keyframe_id,
            "t_capture_unix_ns": e.t_capture_unix_ns,
            "snapshot": snapshot,
        }),
        glb,
    )
}

enum Gone {
    /// The page left or a send failed.
    Left,
    /// One message took longer than the timeout.
    TimedOut,
}

struct Sender<'a> {
    sink: futures_util::stream::SplitSink<WebSocket, Message>,
    shared: &'a Shared,
}

impl Sender<'_> {
    async fn send(&mut self, m: Message) -> Result<(), Gone> {
        match tokio::time::timeout(self.shared.client_timeout, self.sink.send(m)).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_)) => {
                self.shared.counters.send_errors.fetch_add(1, Relaxed);
                Err(Gone::Left)
            }
            Err(_) => Err(Gone::TimedOut),
        }
    }
}

/// The messages one round sends: everything that changed since the page last looked, the
/// status and the newest image first, then the poses, then up to [`CHUNKS_PER_ROUND`] chunks.
/// Returns true when chunks are still waiting.
fn round(shared: &Shared, view: &mut View, out: &mut Vec<Message>) -> bool {
    let c = &shared.counters;
    {
        let s = lock(&shared.status);
        if s.0 != view.status_n {
            view.status_n = s.0;
            let body = String::from_utf8_lossy(&s.1);
            out.push(Message::Text(format!("{{\"type\":\"status\",\"status\":{body}}}").into()));
            c.status_sent.fetch_add(1, Relaxed);
        }
    }
    if let Some(img) = lock(&shared.image).as_ref().filter(|i| i.n != view.image_n) {
        view.image_n = img.n;
        out.push(binary(
            &serde_json::json!({
                "type": "keyframe",
                "id": img.id,
                "seq": img.seq,
                "t_capture_unix_ns": img.t_capture_unix_ns,
                "width": img.width,
                "height": img.height,
            }),
            &img.jpeg,
        ));
        c.images_sent.fetch_add(1, Relaxed);
    }
    let (poses, skipped, head) = lock(&shared.poses).since(view.pose_cursor);
    view.pose_cursor = head;
    if skipped > 0 {
        c.poses_skipped.fetch_add(skipped, Relaxed);
    }
    if !poses.is_empty() {
        c.poses_sent.fetch_add(poses.len() as u64, Relaxed);
        out.push(text(&serde_json::json!({ "type": "poses", "poses": poses })));
    }
    let changes = lock(&shared.chunks).since(view.chunk_cursor, CHUNKS_PER_ROUND);
    match changes {
        Changes::Since { changes, cursor } => {
            let more = changes.len() == CHUNKS_PER_ROUND;
            view.chunk_cursor = cursor;
            for (id, e) in changes {
                chunk_change(shared, view, id, &e, false, out);
            }
            more
        }
        Changes::Resync => {
            c.resyncs.fetch_add(1, Relaxed);
            resync(shared, view, out);
            false
        }
    }
}

fn chunk_change(shared: &Shared, view: &mut View, id: ChunkId, e: &ChunkEntry, snapshot: bool, out: &mut Vec<Message>) {
    let c = &shared.counters;
    match &e.glb {
        None => {
            if view.sent.remove(&id).is_some() {
                c.removals_sent.fetch_add(1, Relaxed);
                out.push(text(&serde_json::json!({ "type": "remove", "id": id.to_string() })));
            }
        }
        Some(glb) => {
            let prev = view.sent.insert(id, e.version);
            if prev == Some(e.version) {
                return;
            }
            if let Some(p) = prev {
                c.versions_skipped.fetch_add(u64::from(e.version.saturating_sub(p + 1)), Relaxed);
            }
            c.chunks_sent.fetch_add(1, Relaxed);
            c.chunk_bytes_sent.fetch_add(glb.len() as u64, Relaxed);
            out.push(chunk_message(id, e, glb, snapshot));
        }
    }
}

/// Compares the page's map with the whole current map: the map's ids (so the page drops any
/// chunk it holds that is gone, after a reconnect too), removals, and every chunk it lacks.
fn resync(shared: &Shared, view: &mut View, out: &mut Vec<Message>) {
    let (all, head) = lock(&shared.chunks).all();
    let live: HashSet<ChunkId> = all.iter().map(|(id, _)| *id).collect();
    let ids: Vec<String> = all.iter().map(|(id, _)| id.to_string()).collect();
    out.push(text(&serde_json::json!({ "type": "map", "chunks": ids })));
    view.sent.retain(|id, _| live.contains(id));
    for (id, e) in &all {
        chunk_change(shared, view, *id, e, true, out);
    }
    view.chunk_cursor = head;
}

/// One page, from the hello to the close.
async fn page(socket: WebSocket, shared: Arc<Shared>) {
    let (sink, mut stream) = socket.split();
    let mut tx = Sender { sink, shared: &shared };
    let mut changed = shared.changed.subscribe();
    // The page sends nothing we need; reading keeps pings answered and notices the close.
    let mut reader = tokio::spawn(async move {
        while let Some(Ok(m)) = stream.next().await {
            if matches!(m, Message::Close(_)) {
                break;
            }
        }
    });
    let mut view = View::default();
    let mut out = Vec::new();
    let hello = {
        let poses = lock(&shared.poses);
        view.pose_cursor = poses.head();
        serde_json::json!({
            "type": "hello",
            "device": shared.device,
            "version": env!("CARGO_PKG_VERSION"),
            "camera": shared.camera,
            "max_clients": shared.max_clients,
            "t_unix_ns": unix_ns_now(),
            "trajectory": poses.trajectory(),
        })
    };
    out.push(text(&hello));
    resync(&shared, &mut view, &mut out);
    tracing::info!(clients = shared.clients.load(Relaxed), "viewer: a page connected");
    let result: Result<(), Gone> = async {
        loop {
            let more = round(&shared, &mut view, &mut out);
            for m in out.drain(..) {
                tx.send(m).await?;
            }
            if more {
                continue;
            }
            if shared.closing.load(Relaxed) {
                let bye = CloseFrame { code: 1001, reason: "appliance stopped".into() };
                let _ = tx.send(Message::Close(Some(bye))).await;
                return Err(Gone::Left);
            }
            tokio::select! {
                r = changed.changed() => if r.is_err() { return Err(Gone::Left) },
                _ = tokio::time::sleep(PING) => tx.send(Message::Ping(Bytes::new())).await?,
                _ = &mut reader => return Err(Gone::Left),
            }
        }
    }
    .await;
    reader.abort();
    if let Err(Gone::TimedOut) = result {
        shared.counters.timed_out.fetch_add(1, Relaxed);
        tracing::warn!(
            timeout_s = shared.client_timeout.as_secs_f64(),
            "viewer: disconnected a page that took longer than viewer.client_timeout_s over one message"
        );
    } else {
        tracing::info!("viewer: a page left");
    }
}

/// Encodes each keyframe image handed over, off the pipeline's threads.
pub(crate) async fn encode_images(shared: Arc<Shared>, capacity: usize) {
    let mut rgb = Vec::with_capacity(capacity);
    let mut n = 0u64;
    loop {
        shared.image_ready.notified().await;
        if shared.closing.load(Relaxed) {
            return;
        }
        let (id, stamp, w, h) = {
            let mut slot = lock(&shared.mailbox);
            if !slot.full {
                continue;
            }
            slot.full = false;
            rgb.clear();
            rgb.extend_from_slice(&slot.rgb);
            (slot.id, slot.stamp, slot.width, slot.height)
        };
        let quality = shared.jpeg_quality;
        let buf = std::mem::take(&mut rgb);
        let done = tokio::task::spawn_blocking(move || {
            let mut jpeg = Vec::new();
            let r = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality).encode(
                &buf,
                w,
                h,
                image::ExtendedColorType::Rgb8,
            );
            (r.map(|()| jpeg), buf)
        })
        .await;
        let Ok((result, buf)) = done else { return };
        rgb = buf;
        match result {
            Ok(jpeg) => {
                n += 1;
                *lock(&shared.image) = Some(crate::state::KeyframeImage {
                    n,
                    id,
                    seq: stamp.seq,
                    t_capture_unix_ns: crate::unix_ns_at(stamp.t_capture),
                    width: w,
                    height: h,
                    jpeg: Bytes::from(jpeg),
                });
                shared.bump();
            }
            Err(e) => tracing::warn!(keyframe = id, "viewer: cannot encode the keyframe image: {e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_viewers_own_page_may_open_the_socket() {
        let mut h = HeaderMap::new();
        h.insert(header::HOST, HeaderValue::from_static("127.0.0.1:8080"));
        assert!(same_origin(&h), "no Origin: not a browser");
        h.insert(header::ORIGIN, HeaderValue::from_static("http://127.0.0.1:8080"));
        assert!(same_origin(&h));
        h.insert(header::ORIGIN, HeaderValue::from_static("https://127.0.0.1:8080"));
        assert!(same_origin(&h));
        h.insert(header::ORIGIN, HeaderValue::from_static("http://evil.example"));
        assert!(!same_origin(&h));
        h.insert(header::ORIGIN, HeaderValue::from_static("null"));
        assert!(!same_origin(&h));
        h.remove(header::HOST);
        h.insert(header::ORIGIN, HeaderValue::from_static("http://127.0.0.1:8080"));
        assert!(!same_origin(&h), "an Origin without a Host is refused");
    }

    #[test]
    fn the_policy_allows_the_pages_import_map_and_nothing_inline_else() {
        use base64::Engine;
        use sha2::Digest;
        let page = std::str::from_utf8(include_bytes!("../web/index.html")).expect("utf-8");
        let open = "<script type=\"importmap\">";
        let start = page.find(open).expect("an import map") + open.len();
        let end = start + page[start..].find("</script>").expect("closed");
        let hash = base64::engine::general_purpose::STANDARD.encode(sha2::Sha256::digest(&page.as_bytes()[start..end]));
        assert!(CSP.contains(&format!("'sha256-{hash}'")), "update CSP for the edited import map: sha256-{hash}");
        assert_eq!(page.matches("<script").count(), 2, "the import map and /viewer.js, nothing else");
        assert!(!CSP.contains("unsafe-inline'; connect") && !CSP.contains("script-src 'self' 'unsafe"));
    }

    #[test]
    fn binary_messages_carry_their_header_length() {
        let Message::Binary(b) = binary(&serde_json::json!({"type": "chunk"}), b"glTF") else { panic!() };
        let n = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
        assert_eq!(&b[4..4 + n], br#"{"type":"chunk"}"#);
        assert_eq!(&b[4 + n..], b"glTF");
    }
}
