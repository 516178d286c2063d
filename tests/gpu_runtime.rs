//! The GPU runtime: device choice, byte accounting, limits, transfers.

mod common;

use omnisplat::gpu::{Compute, DeviceChoice, GpuContext, GpuOptions, SegmentedBuffer};
use omnisplat::Error;

#[test]
fn an_unknown_adapter_is_no_adapter_for_gpu_and_cpu_for_auto() {
    let options = GpuOptions {
        adapter_name: Some("no-such-adapter-xyzzy".into()),
        ..Default::default()
    };
    match Compute::open_with(DeviceChoice::Gpu, options.clone()) {
        Err(Error::NoAdapter(why)) => assert!(why.contains("xyzzy"), "{why}"),
        Err(e) => panic!("expected NoAdapter, got {e}"),
        Ok(_) => panic!("expected NoAdapter, got a device"),
    }
    // auto never picks a software adapter: lavapipe is slower than the CPU paths.
    if let Some(gpu) = common::gpu_or_skip("auto on a software adapter") {
        let software = gpu.gpu().unwrap().report().software;
        let auto = Compute::open(DeviceChoice::Auto).unwrap();
        assert_eq!(auto.gpu().is_some(), !software);
    }
    let auto = Compute::open_with(DeviceChoice::Auto, options).unwrap();
    assert!(auto.gpu().is_none());
    assert_eq!(auto.traffic(), omnisplat::gpu::Traffic::default());
    assert_eq!(auto.peak_device_bytes(), 0);
    assert!(Compute::open(DeviceChoice::Cpu).unwrap().gpu().is_none());
}

fn context(cap: Option<u64>) -> Option<GpuContext> {
    common::gpu_or_skip("gpu runtime")?;
    Some(
        GpuContext::new(GpuOptions {
            binding_cap_bytes: cap,
            sentinel: Some(0xDEAD_BEEF),
            adapter_name: None,
            fail_allocations_after: None,
            profile: false,
        })
        .unwrap(),
    )
}

#[test]
fn every_allocation_is_counted_live_and_at_peak_and_the_pool_reuses() {
    let Some(ctx) = context(None) else { return };
    ctx.trim_pool();
    let base = ctx.memory();
    let a = ctx.storage_buffer("a", 1 << 20).unwrap();
    let b = ctx.storage_buffer("b", 3 << 20).unwrap();
    let m = ctx.memory();
    assert_eq!(m.live_bytes - base.live_bytes, 4 << 20);
    drop(a);
    drop(b);
    // Idle in the pool: still on the device, so still counted.
    assert_eq!(ctx.memory().live_bytes - base.live_bytes, 4 << 20);
    assert_eq!(ctx.pool_idle_bytes(), 4 << 20);
    // Same size class: handed out again, no new allocation.
    let reuses = ctx.pool_reuses();
    let c = ctx.storage_buffer("c", (1 << 20) - 100).unwrap();
    assert_eq!(ctx.pool_reuses(), reuses + 1);
    assert_eq!(c.size(), (1 << 20) - 100);
    assert_eq!(c.capacity(), 1 << 20);
    let m2 = ctx.memory();
    assert_eq!(m2.allocations - base.allocations, 2);
    assert!(m2.peak_bytes - base.live_bytes >= 4 << 20);
    drop(c);
    assert_eq!(ctx.trim_pool(), 4 << 20);
    assert_eq!(ctx.memory().live_bytes, base.live_bytes);
    ctx.reset_peak_memory();
    assert_eq!(ctx.memory().peak_bytes, ctx.memory().live_bytes);
}

#[test]
fn the_pool_never_holds_more_than_its_idle_cap() {
    let Some(ctx) = context(None) else { return };
    ctx.trim_pool();
    let base = ctx.memory().live_bytes;
    let bufs: Vec<_> = (0..6)
        .map(|i| ctx.storage_buffer(&format!("b{i}"), 16 << 20).unwrap())
        .collect();
    drop(bufs);
    assert!(ctx.pool_idle_bytes() <= omnisplat::gpu::IDLE_CAP_BYTES);
    assert!(ctx.memory().live_bytes - base <= omnisplat::gpu::IDLE_CAP_BYTES);
    ctx.trim_pool();
}

#[test]
fn a_batch_of_many_dispatches_submits_once_and_waits_once() {
    use omnisplat::kernels::prefix_sum::{self, ScanMode};
    let Some(ctx) = context(Some(16 << 10)) else {
        return;
    };
    // 50,000 words over 16 KiB bindings: 13 segments, a three-level scan.
    let words: Vec<u32> = (0..50_000u32).map(|i| i % 7).collect();
    let input = SegmentedBuffer::from_words(&ctx, "scan input", &words).unwrap();
    let before = ctx.traffic();
    let mut batch = ctx.batch("test");
    let (out, total) = prefix_sum::record(&mut batch, &input, ScanMode::Raw).unwrap();
    let (out2, total2) = prefix_sum::record(&mut batch, &out, ScanMode::Predicate).unwrap();
    let slots = out2.read_prefix(&mut batch, out2.len());
    let t1 = batch.read_words(&total, 0, 1);
    let t2 = batch.read_words(&total2, 0, 1);
    let back = batch.finish().unwrap();
    let d = ctx.traffic().since(&before);
    assert_eq!((d.submissions, d.host_waits), (1, 1), "{d:?}");
    assert!(d.dispatches >= 20, "{d:?}");
    // What was asked for and nothing more: two arrays' worth is not read.
    assert_eq!(d.bytes_read_back, 50_000 * 4 + 8);
    let (want, want_total) = prefix_sum::exclusive_scan_reference(&words, ScanMode::Raw);
    let (want2, want_total2) = prefix_sum::exclusive_scan_reference(&want, ScanMode::Predicate);
    assert_eq!(back.words(t1)[0], want_total);
    assert_eq!(back.words(t2)[0], want_total2);
    assert_eq!(slots.words(&back), want2);
}

#[test]
fn scratch_reuse_inside_a_batch_keeps_results_that_are_still_to_be_read() {
    use omnisplat::kernels::prefix_sum::{self, ScanMode};
    let Some(ctx) = context(None) else { return };
    let words: Vec<u32> = (0..10_000u32).collect();
    let input = SegmentedBuffer::from_words(&ctx, "scan input", &words).unwrap();
    let mut batch = ctx.batch("test");
    // Each scan's output is read and then dropped: the next scan's scratch
    // must not take it before the batch copies it out.
    let mut slots = Vec::new();
    for mode in [ScanMode::Raw, ScanMode::Predicate, ScanMode::Raw] {
        let (out, _) = prefix_sum::record(&mut batch, &input, mode).unwrap();
        slots.push((mode, out.read_prefix(&mut batch, out.len())));
    }
    let back = batch.finish().unwrap();
    for (mode, s) in slots {
        assert_eq!(
            s.words(&back),
            prefix_sum::exclusive_scan_reference(&words, mode).0
        );
    }
}

#[test]
fn a_buffer_over_the_device_limit_is_an_over_limit_error() {
    let Some(ctx) = context(None) else { return };
    let too_big = ctx.limits().max_buffer_size + 4;
    match ctx.storage_buffer("huge", too_big) {
        Err(Error::OverLimit { limit_name, .. }) => assert_eq!(limit_name, "max_buffer_size"),
        Err(e) => panic!("expected OverLimit, got {e}"),
        Ok(_) => panic!("a buffer over max_buffer_size was created"),
    }
    assert!(ctx.check("after refused allocation").is_ok());
}

#[test]
fn fresh_buffers_hold_the_sentinel_and_uploads_round_trip() {
    let Some(ctx) = context(Some(16 << 10)) else {
        return;
    };
    let fresh = ctx.storage_buffer("fresh", 64).unwrap();
    assert!(ctx
        .read_all_words(&fresh)
        .unwrap()
        .iter()
        .all(|&w| w == 0xDEAD_BEEF));
    // 10,000 words over 16 KiB bindings: three segments, the last partial.
    let words: Vec<u32> = (0..10_000u32)
        .map(|i| i.wrapping_mul(2_654_435_761))
        .collect();
    let seg = SegmentedBuffer::from_words(&ctx, "round trip", &words).unwrap();
    assert_eq!(seg.segment_count(), 3);
    assert_eq!(seg.segment_range(2), (8192, 1808));
    assert_eq!(seg.to_words(&ctx).unwrap(), words);
    assert_eq!(seg.read_word(&ctx, 9999).unwrap(), words[9999]);
}

#[test]
fn readbacks_larger_than_the_staging_chunk_are_complete() {
    let Some(ctx) = context(None) else { return };
    // 40 MiB: more than one 32 MiB staging chunk.
    let words: Vec<u32> = (0..(10u32 << 20)).collect();
    let buf = ctx.upload_words("big", &words).unwrap();
    let back = ctx.read_all_words(&buf).unwrap();
    assert_eq!(back.len(), words.len());
    assert!(back == words);
    let tail = ctx.read_words(&buf, words.len() as u64 - 3, 3).unwrap();
    assert_eq!(tail, &words[words.len() - 3..]);
    // 40 MiB fits one 64 MiB staging round: one submission, one wait.
    let before = ctx.traffic();
    let _ = ctx.read_all_words(&buf).unwrap();
    let d = ctx.traffic().since(&before);
    assert_eq!((d.submissions, d.host_waits), (1, 1), "{d:?}");
    assert_eq!(d.bytes_read_back, 40 << 20);
}

#[test]
fn profiling_times_every_dispatch_by_kernel_when_the_adapter_has_timestamps() {
    use omnisplat::kernels::prefix_sum::{self, ScanMode};
    if common::gpu_or_skip("kernel timestamps").is_none() {
        return;
    }
    let ctx = GpuContext::new(GpuOptions {
        profile: true,
        ..Default::default()
    })
    .unwrap();
    if !ctx.profiling() {
        eprintln!(
            "SKIPPED: kernel timestamps: {} has no TIMESTAMP_QUERY",
            ctx.report().name
        );
        return;
    }
    ctx.reset_peak_memory();
    let words: Vec<u32> = (0..300_000u32).collect();
    let input = SegmentedBuffer::from_words(&ctx, "scan input", &words).unwrap();
    let before = ctx.traffic();
    let mut batch = ctx.batch("timed");
    let (out, _) = prefix_sum::record(&mut batch, &input, ScanMode::Raw).unwrap();
    let slots = out.read_prefix(&mut batch, 3);
    let back = batch.finish().unwrap();
    assert_eq!(slots.words(&back), [0, 0, 1]);
    let dispatches = ctx.traffic().since(&before).dispatches;
    let times = ctx.kernel_times();
    eprintln!("{times:?}");
    let timed: u64 = times.values().map(|t| t.dispatches).sum();
    assert_eq!(timed, dispatches);
    assert!(times.contains_key("prefix_sum::scan_blocks"), "{times:?}");
    assert!(times.contains_key("prefix_sum::reduce_blocks"), "{times:?}");
    assert!(
        times.values().all(|t| t.seconds > 0.0 && t.seconds < 10.0),
        "{times:?}"
    );
}

#[test]
fn a_lost_device_is_a_device_lost_error_not_a_panic() {
    use omnisplat::kernels::prefix_sum::{self, ScanMode};
    let Some(ctx) = context(None) else { return };
    let words: Vec<u32> = (0..5000u32).collect();
    let ctx = std::sync::Arc::new(ctx);
    let compute = Compute::Gpu(ctx.clone());
    assert!(prefix_sum::exclusive_scan(&compute, &words, ScanMode::Raw).is_ok());
    ctx.destroy_device();
    match prefix_sum::exclusive_scan(&compute, &words, ScanMode::Raw) {
        Err(Error::DeviceLost(why)) => eprintln!("lost: {why}"),
        Err(e) => panic!("expected DeviceLost, got {e:?}"),
        Ok(_) => panic!("a scan on a destroyed device succeeded"),
    }
}
