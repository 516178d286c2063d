//! A small cost model: what a stage's [`Traffic`] would cost on a named
//! reference GPU. It is a model, not a measurement.
//!
//! ```text
//! t = waits · sync_latency  +  submissions · submit_overhead
//!   + (bytes_up + bytes_back) / pcie_bandwidth
//!   + bytes_bound / memory_bandwidth
//!   + dispatches · dispatch_overhead
//! ```
//!
//! `bytes_bound` over-counts what kernels touch (a buffer bound but read in
//! part), and kernels that are compute-bound (Harris sums, BRIEF tests) cost
//! more than their bytes, so the device term is a floor for memory-bound
//! kernels and only an order of magnitude for the rest. The host terms
//! (waits, PCIe) are the ones this model exists for: they are what removing a
//! round trip changes, and they dominate on a discrete GPU whenever a stage
//! waits per kernel.

use serde::Serialize;

use super::counters::Traffic;

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CostModel {
    pub name: &'static str,
    /// Device memory bandwidth, bytes/s.
    pub memory_bandwidth: f64,
    /// Host <-> device bandwidth, bytes/s (each direction).
    pub pcie_bandwidth: f64,
    /// One host wait on the device (submit -> fence -> wake), seconds.
    pub sync_latency: f64,
    /// One queue submission, seconds of host time.
    pub submit_overhead: f64,
    /// One dispatch (launch and barrier), seconds of device time.
    pub dispatch_overhead: f64,
}

impl CostModel {
    /// The users' card: RTX 4080 (716.8 GB/s GDDR6X), PCIe 4.0 x16 at about
    /// 25 GB/s in practice, about 50 µs per host round trip.
    pub const RTX_4080: CostModel = CostModel {
        name: "RTX 4080 (model)",
        memory_bandwidth: 716.8e9,
        pcie_bandwidth: 25e9,
        sync_latency: 50e-6,
        submit_overhead: 10e-6,
        dispatch_overhead: 3e-6,
    };

    pub fn estimate(&self, t: &Traffic) -> CostEstimate {
        let sync =
            t.host_waits as f64 * self.sync_latency + t.submissions as f64 * self.submit_overhead;
        let transfer = (t.bytes_uploaded + t.bytes_read_back) as f64 / self.pcie_bandwidth;
        let device = t.bytes_bound as f64 / self.memory_bandwidth
            + t.dispatches as f64 * self.dispatch_overhead;
        CostEstimate {
            model: self.name,
            sync_seconds: sync,
            transfer_seconds: transfer,
            device_seconds: device,
            total_seconds: sync + transfer + device,
        }
    }
}

/// The model's split of one [`Traffic`] into time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CostEstimate {
    pub model: &'static str,
    pub sync_seconds: f64,
    pub transfer_seconds: f64,
    pub device_seconds: f64,
    pub total_seconds: f64,
}

impl CostEstimate {
    pub fn summary(&self) -> String {
        format!(
            "{}: {:.2} ms estimated ({:.2} sync, {:.2} transfer, {:.2} device)",
            self.model,
            self.total_seconds * 1e3,
            self.sync_seconds * 1e3,
            self.transfer_seconds * 1e3,
            self.device_seconds * 1e3
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_term_scales_with_its_count() {
        let m = CostModel::RTX_4080;
        let zero = m.estimate(&Traffic::default());
        assert_eq!(zero.total_seconds, 0.0);
        let waits = m.estimate(&Traffic {
            host_waits: 1000,
            ..Default::default()
        });
        assert!((waits.sync_seconds - 0.05).abs() < 1e-12);
        let pcie = m.estimate(&Traffic {
            bytes_read_back: 25_000_000_000,
            ..Default::default()
        });
        assert!((pcie.transfer_seconds - 1.0).abs() < 1e-12);
        let dev = m.estimate(&Traffic {
            bytes_bound: 716_800_000_000,
            ..Default::default()
        });
        assert!((dev.device_seconds - 1.0).abs() < 1e-12);
        // Fewer waits, same bytes: cheaper.
        let a = Traffic {
            host_waits: 500,
            submissions: 500,
            bytes_bound: 1 << 30,
            ..Default::default()
        };
        let b = Traffic {
            host_waits: 1,
            submissions: 1,
            ..a
        };
        assert!(m.estimate(&b).total_seconds < m.estimate(&a).total_seconds);
    }
}
