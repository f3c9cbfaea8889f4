//! What the publisher reports: totals for the status message, the status line and the end of
//! a run.

/// The publisher's counters as of one moment.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct PublishReport {
    /// Chunk versions handed over by the mapper.
    pub mesh_updates: u64,
    /// Replaced in the queue by a newer version of the same chunk.
    pub mesh_superseded: u64,
    /// Pushed out of a full queue.
    pub mesh_dropped: u64,
    /// Chunk samples sent.
    pub mesh_sent: u64,
    /// Chunk removals sent.
    pub mesh_deleted: u64,
    /// GLB bytes sent.
    pub mesh_bytes: u64,
    /// Chunks that could not be encoded.
    pub encode_errors: u64,
    /// Chunks waiting now.
    pub mesh_waiting: usize,
    /// Chunks the queryable serves now.
    pub chunks_held: usize,
    /// GLB bytes held for the queryable.
    pub chunk_bytes_held: usize,
    /// Poses handed over.
    pub poses: u64,
    /// Poses dropped (ring full).
    pub poses_dropped: u64,
    /// Poses sent.
    pub poses_sent: u64,
    /// Keyframe images sent.
    pub keyframes_sent: u64,
    /// Keyframe images replaced before sending.
    pub keyframes_replaced: u64,
    /// Keyframe images skipped (mailbox busy).
    pub keyframes_busy: u64,
    /// Status messages sent.
    pub status_sent: u64,
    /// Queries answered.
    pub queries: u64,
    /// Replies sent to queries.
    pub query_replies: u64,
    /// zenoh operations that failed.
    pub send_errors: u64,
    /// Chunk versions and removals not sent because no subscriber matched.
    pub mesh_unrouted: u64,
    /// Poses, images and status messages not sent because no subscriber matched (or no
    /// session was open).
    pub unrouted: u64,
    /// The ROS 2 side, when `[ros2]` is on.
    pub ros2: Option<super::Ros2Report>,
}

/// The run's totals, one line, as `endo-edge run` prints them at exit.
impl std::fmt::Display for PublishReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} chunk versions, {} sent ({} MiB), {} superseded, {} dropped, {} deleted, {} unrouted; {} poses sent ({} dropped); ",
            self.mesh_updates,
            self.mesh_sent,
            self.mesh_bytes >> 20,
            self.mesh_superseded,
            self.mesh_dropped,
            self.mesh_deleted,
            self.mesh_unrouted,
            self.poses_sent,
            self.poses_dropped
        )?;
        write!(
            f,
            "{} keyframe images ({} replaced); {} status; {} queries ({} replies); {} send errors; {} unrouted",
            self.keyframes_sent,
            self.keyframes_replaced,
            self.status_sent,
            self.queries,
            self.query_replies,
            self.send_errors,
            self.unrouted
        )?;
        if let Some(r) = &self.ros2 {
            write!(
                f,
                "; ROS 2 {}: {} poses, {} tf, {} markers ({} superseded, {} dropped), {} images, {} status, {} unrouted, {} send errors",
                r.node,
                r.poses_sent,
                r.tf_sent,
                r.markers_sent,
                r.markers_superseded,
                r.markers_dropped,
                r.images_sent,
                r.status_sent,
                r.unrouted,
                r.send_errors
            )?;
        }
        Ok(())
    }
}

impl PublishReport {
    /// The short form for the status line: chunks, poses and keyframes so far.
    pub fn status(&self) -> impl std::fmt::Display + '_ {
        struct Status<'a>(&'a PublishReport);
        impl std::fmt::Display for Status<'_> {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                let r = self.0;
                write!(
                    f,
                    "publish {} chunks ({} superseded, {} dropped, {} waiting), {} poses ({} dropped), {} keyframes, {} unrouted",
                    r.mesh_sent,
                    r.mesh_superseded,
                    r.mesh_dropped,
                    r.mesh_waiting,
                    r.poses_sent,
                    r.poses_dropped,
                    r.keyframes_sent,
                    r.mesh_unrouted + r.unrouted
                )?;
                if let Some(r2) = &r.ros2 {
                    write!(
                        f,
                        " | ros2 {} poses, {} markers, {} images",
                        r2.poses_sent, r2.markers_sent, r2.images_sent
                    )?;
                }
                Ok(())
            }
        }
        Status(self)
    }
}
