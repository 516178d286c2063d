//! What the host asks of the device: submissions, host waits, bytes moved
//! each way, dispatches and the bytes they bind. Every stage records the
//! difference over its run in `stage.json` (`gpu_traffic`), and every GPU
//! benchmark prints it, so a change that removes a round trip shows up as a
//! number even where only lavapipe is at hand. [`super::CostModel`] turns
//! the counts into an estimated time on a named reference GPU.

use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

#[derive(Debug, Default)]
pub struct TrafficCounters {
    submissions: AtomicU64,
    host_waits: AtomicU64,
    bytes_uploaded: AtomicU64,
    bytes_read_back: AtomicU64,
    dispatches: AtomicU64,
    workgroups: AtomicU64,
    bytes_bound: AtomicU64,
    max_groups: AtomicU64,
    max_segments: AtomicU64,
}

/// A snapshot (or the difference of two) of [`TrafficCounters`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Traffic {
    /// Command buffers handed to the queue.
    pub submissions: u64,
    /// Times the host blocked on the device (a submission's completion or a map).
    pub host_waits: u64,
    /// Host -> device bytes (queue writes of data and uniforms).
    pub bytes_uploaded: u64,
    /// Device -> host bytes (mapped readbacks).
    pub bytes_read_back: u64,
    /// Compute dispatches recorded.
    pub dispatches: u64,
    /// Workgroups those dispatches launched.
    pub workgroups: u64,
    /// Sum over dispatches of the storage bytes each one binds: an upper
    /// bound on the device-memory traffic of the kernels (each bound byte
    /// read or written once), the input of the cost model's bandwidth term.
    pub bytes_bound: u64,
}

impl Traffic {
    /// `self - before`, for the traffic of one stage or one call.
    pub fn since(&self, before: &Traffic) -> Traffic {
        Traffic {
            submissions: self.submissions - before.submissions,
            host_waits: self.host_waits - before.host_waits,
            bytes_uploaded: self.bytes_uploaded - before.bytes_uploaded,
            bytes_read_back: self.bytes_read_back - before.bytes_read_back,
            dispatches: self.dispatches - before.dispatches,
            workgroups: self.workgroups - before.workgroups,
            bytes_bound: self.bytes_bound - before.bytes_bound,
        }
    }

    /// One line for logs and benchmark output.
    pub fn summary(&self) -> String {
        format!(
            "{} submissions, {} host waits, {} dispatches, {:.2} MB up, {:.2} MB back",
            self.submissions,
            self.host_waits,
            self.dispatches,
            self.bytes_uploaded as f64 / 1e6,
            self.bytes_read_back as f64 / 1e6
        )
    }
}

impl TrafficCounters {
    pub fn snapshot(&self) -> Traffic {
        Traffic {
            submissions: self.submissions.load(Ordering::SeqCst),
            host_waits: self.host_waits.load(Ordering::SeqCst),
            bytes_uploaded: self.bytes_uploaded.load(Ordering::SeqCst),
            bytes_read_back: self.bytes_read_back.load(Ordering::SeqCst),
            dispatches: self.dispatches.load(Ordering::SeqCst),
            workgroups: self.workgroups.load(Ordering::SeqCst),
            bytes_bound: self.bytes_bound.load(Ordering::SeqCst),
        }
    }

    /// The most workgroups any single dispatch launched since the last reset.
    pub fn max_groups(&self) -> u64 {
        self.max_groups.load(Ordering::SeqCst)
    }

    /// The most binding segments any one device array (a
    /// [`super::SegmentedBuffer`]) was split into since the last reset.
    pub fn max_segments(&self) -> u64 {
        self.max_segments.load(Ordering::SeqCst)
    }

    /// Restart the largest-dispatch and most-segments watermarks (the
    /// conformance runner, per case).
    pub fn reset_watermarks(&self) {
        self.max_groups.store(0, Ordering::SeqCst);
        self.max_segments.store(0, Ordering::SeqCst);
    }

    pub(crate) fn segmented(&self, segments: u64) {
        self.max_segments.fetch_max(segments, Ordering::SeqCst);
    }

    pub(crate) fn submitted(&self) {
        self.submissions.fetch_add(1, Ordering::SeqCst);
    }

    pub(crate) fn waited(&self) {
        self.host_waits.fetch_add(1, Ordering::SeqCst);
    }

    pub(crate) fn uploaded(&self, bytes: u64) {
        self.bytes_uploaded.fetch_add(bytes, Ordering::SeqCst);
    }

    pub(crate) fn read_back(&self, bytes: u64) {
        self.bytes_read_back.fetch_add(bytes, Ordering::SeqCst);
    }

    /// The work of indirect dispatches, once the host knows what ran (see
    /// [`super::Batch::dispatch_indirect`]): `runs` of them launched `groups`
    /// workgroups binding `bytes_bound` each. The dispatches themselves were
    /// counted when recorded.
    pub fn indirect_work(&self, runs: u64, groups: u64, bytes_bound: u64) {
        self.workgroups.fetch_add(runs * groups, Ordering::SeqCst);
        self.bytes_bound
            .fetch_add(runs * bytes_bound, Ordering::SeqCst);
        if runs > 0 {
            self.max_groups.fetch_max(groups, Ordering::SeqCst);
        }
    }

    pub(crate) fn dispatched(&self, groups: u64, bytes_bound: u64) {
        self.dispatches.fetch_add(1, Ordering::SeqCst);
        self.workgroups.fetch_add(groups, Ordering::SeqCst);
        self.bytes_bound.fetch_add(bytes_bound, Ordering::SeqCst);
        self.max_groups.fetch_max(groups, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn since_is_the_difference() {
        let c = TrafficCounters::default();
        c.submitted();
        c.uploaded(100);
        let before = c.snapshot();
        c.submitted();
        c.waited();
        c.read_back(8);
        c.dispatched(70_000, 1024);
        c.dispatched(3, 16);
        let d = c.snapshot().since(&before);
        assert_eq!(
            d,
            Traffic {
                submissions: 1,
                host_waits: 1,
                bytes_uploaded: 0,
                bytes_read_back: 8,
                dispatches: 2,
                workgroups: 70_003,
                bytes_bound: 1040,
            }
        );
        assert_eq!(c.max_groups(), 70_000);
        c.reset_watermarks();
        assert_eq!(c.max_groups(), 0);
    }
}
