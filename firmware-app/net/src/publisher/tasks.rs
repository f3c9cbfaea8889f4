//! The publisher's tasks on the tokio runtime: mesh chunks, poses, keyframe images and the
//! late-join queryable.

use super::*;

pub(super) fn count<T, E: std::fmt::Display>(shared: &Shared, r: Result<T, E>, ok: &AtomicU64) {
    match r {
        Ok(_) => {
            ok.fetch_add(1, Relaxed);
        }
        Err(e) => {
            let n = shared.counters.send_errors.fetch_add(1, Relaxed);
            if n < 5 {
                tracing::warn!("publisher: send failed: {e}");
            }
        }
    }
}

/// The next item that `take` gives, waiting on `ready` while there is none; `None` once the
/// publisher is closing and nothing is left.
pub(super) async fn next<T>(
    closing: &AtomicBool,
    ready: &tokio::sync::Notify,
    mut take: impl FnMut() -> Option<T>,
) -> Option<T> {
    loop {
        if let Some(x) = take() {
            return Some(x);
        }
        if closing.load(Relaxed) {
            return None;
        }
        ready.notified().await;
    }
}

/// What [`MeshQueue::push`] did, counted.
pub(super) fn count_pushed(p: Pushed, superseded: &AtomicU64, dropped: &AtomicU64) {
    match p {
        Pushed::Queued => {}
        Pushed::Superseded => {
            superseded.fetch_add(1, Relaxed);
        }
        Pushed::DroppedOldest(_) => {
            dropped.fetch_add(1, Relaxed);
        }
    }
}

/// True when a subscriber somewhere matches `publisher`'s key expression (an error counts as
/// a match, so that the send is tried and its error counted).
pub(super) async fn matched(publisher: &zenoh::pubsub::Publisher<'_>) -> bool {
    publisher.matching_status().await.map_or(true, |m| m.matching())
}

/// A publisher on a key family (`.../mesh/**`) that only says whether anyone subscribes.
async fn probe(session: &zenoh::Session, key: String) -> Option<zenoh::pubsub::Publisher<'static>> {
    match session.declare_publisher(key.clone()).await {
        Ok(p) => Some(p),
        Err(e) => {
            tracing::warn!("publisher: cannot declare {key}: {e}; sends there are counted as sent");
            None
        }
    }
}

/// Counts one message with no subscriber in `counter`; true when that was so (and it is not
/// to be sent).
async fn unrouted(probe: Option<&zenoh::pubsub::Publisher<'_>>, counter: &AtomicU64) -> bool {
    let Some(p) = probe else { return false };
    if matched(p).await {
        return false;
    }
    counter.fetch_add(1, Relaxed);
    true
}

pub(super) async fn mesh_task(shared: Arc<Shared>, session: zenoh::Session) {
    let probe = probe(&session, shared.keys.mesh_all()).await;
    while let Some(p) = next(&shared.closing, &shared.mesh_ready, || lock(&shared.mesh).pop()).await {
        if unrouted(probe.as_ref(), &shared.counters.mesh_unrouted).await {
            continue;
        }
        let key = shared.keys.mesh(p.id);
        match p.payload {
            Some(bytes) => {
                let len = bytes.len() as u64;
                let r = session
                    .put(&key, bytes)
                    .congestion_control(CongestionControl::Block)
                    .priority(Priority::Data)
                    .encoding(zenoh::bytes::Encoding::from(GLB_ENCODING))
                    .attachment(p.stamp.to_bytes())
                    .await;
                if r.is_ok() {
                    shared.counters.mesh_bytes.fetch_add(len, Relaxed);
                }
                count(&shared, r, &shared.counters.mesh_sent);
            }
            None => {
                let r = session
                    .delete(&key)
                    .congestion_control(CongestionControl::Block)
                    .attachment(p.stamp.to_bytes())
                    .await;
                count(&shared, r, &shared.counters.mesh_deleted);
            }
        }
    }
}

pub(super) async fn pose_task(shared: Arc<Shared>, session: zenoh::Session) {
    let key = shared.keys.pose();
    let publisher = match session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::DataHigh)
        .express(true)
        .await
    {
        Ok(p) => p,
        Err(e) => {
            tracing::error!("publisher: cannot declare {key}: {e}; poses are not published");
            return;
        }
    };
    while let Some(s) = next(&shared.closing, &shared.pose_ready, || shared.poses.pop()).await {
        if unrouted(Some(&publisher), &shared.counters.unrouted).await {
            continue;
        }
        let stamp = WireStamp::of(&s.stamp);
        let payload = serde_json::to_vec(&pose_json(s.stamp.seq, s.stamp.t_source_s, &s.pose)).unwrap_or_default();
        let r = publisher.put(payload).attachment(stamp.to_bytes()).await;
        count(&shared, r, &shared.counters.poses_sent);
    }
}

pub(super) async fn status_task(shared: Arc<Shared>, session: zenoh::Session) {
    let key = shared.keys.status();
    let publisher = match session.declare_publisher(key.clone()).congestion_control(CongestionControl::Drop).await {
        Ok(p) => p,
        Err(e) => {
            tracing::error!("publisher: cannot declare {key}: {e}; status messages are not published");
            return;
        }
    };
    while let Some((payload, stamp)) = next(&shared.closing, &shared.status_ready, || lock(&shared.status).take()).await
    {
        if unrouted(Some(&publisher), &shared.counters.unrouted).await {
            continue;
        }
        let r = publisher.put(payload).attachment(stamp.to_bytes()).await;
        count(&shared, r, &shared.counters.status_sent);
    }
}

pub(super) async fn image_task(shared: Arc<Shared>, session: zenoh::Session) {
    let probe = probe(&session, format!("{}/keyframe/**", shared.keys.root)).await;
    // The encoder's own buffer, swapped with the mailbox's: no copy and no allocation per image.
    let mut buf: Vec<u8> = Vec::with_capacity(lock(&shared.image).rgb.capacity());
    loop {
        let taken = {
            let mut slot = lock(&shared.image);
            if slot.full {
                slot.full = false;
                std::mem::swap(&mut slot.rgb, &mut buf);
                Some((slot.id, slot.stamp, slot.width, slot.height))
            } else {
                None
            }
        };
        let Some((id, frame_stamp, w, h)) = taken else {
            if shared.closing.load(Relaxed) {
                break;
            }
            shared.image_ready.notified().await;
            continue;
        };
        // ROS 2 subscribers are checked by the ROS 2 image task, which takes the same JPEG.
        let to_zenoh = !unrouted(probe.as_ref(), &shared.counters.unrouted).await;
        if !to_zenoh && shared.ros2.is_none() {
            // The image stays in `buf`, whose capacity the next swap reuses.
            continue;
        }
        let quality = shared.jpeg_quality;
        let rgb = std::mem::take(&mut buf);
        let encoded = tokio::task::spawn_blocking(move || {
            let mut jpeg = Vec::new();
            let r = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality).encode(
                &rgb,
                w,
                h,
                image::ExtendedColorType::Rgb8,
            );
            (r.map(|_| jpeg), rgb)
        })
        .await;
        let Ok((jpeg, rgb)) = encoded else { break };
        buf = rgb;
        match jpeg {
            Ok(jpeg) => {
                let stamp = WireStamp::of(&frame_stamp);
                let jpeg = match &shared.ros2 {
                    Some(r2) if to_zenoh => {
                        r2.on_jpeg(stamp.t_capture_unix_ns, jpeg.clone());
                        jpeg
                    }
                    Some(r2) => {
                        r2.on_jpeg(stamp.t_capture_unix_ns, jpeg);
                        continue;
                    }
                    None => jpeg,
                };
                let r = session
                    .put(shared.keys.keyframe_image(id), jpeg)
                    .congestion_control(CongestionControl::Block)
                    .priority(Priority::DataLow)
                    .encoding(zenoh::bytes::Encoding::IMAGE_JPEG)
                    .attachment(stamp.to_bytes())
                    .await;
                count(&shared, r, &shared.counters.keyframes_sent);
            }
            Err(e) => {
                shared.counters.encode_errors.fetch_add(1, Relaxed);
                tracing::warn!(keyframe = id, "cannot encode the keyframe image: {e}");
            }
        }
    }
}

pub(super) async fn query_task(
    shared: Arc<Shared>,
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
) {
    while let Ok(query) = queryable.recv_async().await {
        shared.counters.queries.fetch_add(1, Relaxed);
        let chunks = lock(&shared.store).snapshot();
        for (id, payload, stamp) in chunks {
            let Ok(key) = KeyExpr::try_from(shared.keys.mesh(id)) else {
                continue;
            };
            if !query.key_expr().intersects(&key) {
                continue;
            }
            let r = query
                .reply(key, payload)
                .encoding(zenoh::bytes::Encoding::from(GLB_ENCODING))
                .attachment(stamp.to_bytes())
                .await;
            count(&shared, r, &shared.counters.query_replies);
        }
    }
}
