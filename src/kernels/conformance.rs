//! The kernel contract, executable.
//!
//! Every kernel has `kernels-spec/NAME.toml` describing what it computes, its
//! entry points and bindings, the CPU reference it must match, the tolerance,
//! and its conformance cases. This module reads those specs, checks them
//! against naga's reflection of `shaders/NAME.wgsl`, and runs each case on a
//! GPU adapter against the CPU reference. `tests/conformance.rs` drives it.
//!
//! A case lists the contract categories it `covers`; the runner verifies each
//! claim from what actually happened (element count, the largest dispatch,
//! the number of binding segments), so a spec cannot claim coverage it lacks.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use super::{
    colorize, compact, cubemap_erp, erp_cubemap, fpfh, fpfh_match, icp, orb_describe, orb_fast,
    orb_match, orb_pyramid, orb_select, prefix_sum, prism, radix_sort, splat_intersect,
    splat_raster_bwd, splat_raster_fwd, voxel_grid,
};
use super::{splat_adam, splat_loss};
use crate::error::{Error, Result};
use crate::geometry::cubemap::Face;
use crate::gpu::{Compute, GpuContext, GpuOptions, SegmentedBuffer};
use crate::io::image::{unpack, PackedImage};

/// Fresh buffers in conformance runs are filled with this word.
pub const SENTINEL: u32 = 0xDEAD_BEEF;

/// Categories every spec must cover (see DEVELOPERS.md).
pub const REQUIRED_COVERAGE: [&str; 5] = [
    "empty",
    "one_element",
    "non_multiple_of_workgroup",
    "over_65535_workgroups",
    "extreme_values",
];

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KernelSpec {
    pub name: String,
    pub shader: String,
    pub host: String,
    pub summary: String,
    pub reference: String,
    pub tolerance: Tolerance,
    /// Arrays are segmented: the spec must also cover `over_one_binding`.
    #[serde(default)]
    pub segmented: bool,
    #[serde(default)]
    pub notes: Option<String>,
    /// Required categories that cannot apply to this kernel, each with why.
    #[serde(default)]
    pub exempt: Vec<Exemption>,
    pub cases: Vec<CaseSpec>,
    /// Invocations per workgroup of each compute entry point, read from the
    /// shader when the spec is loaded (the spec does not restate the
    /// interface: naga's reflection is the one statement of it).
    #[serde(skip)]
    pub workgroup_sizes: Vec<u64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Exemption {
    pub category: String,
    pub why: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tolerance {
    /// Largest allowed |gpu - reference| per element (per channel for images).
    pub max_abs: u32,
    pub why: String,
}

/// One conformance case. The common fields are typed; kernel-specific ones
/// (`key_bits`, `face_size`, ...) are in `extra` and read through the typed
/// getters, which reject keys the kernel does not know (see [`CaseSpec::allow`]).
#[derive(Debug, Clone, Deserialize)]
pub struct CaseSpec {
    pub name: String,
    pub covers: Vec<String>,
    /// Elements (for arrays).
    #[serde(default)]
    pub n: u64,
    /// random | zeros | max | extremes | ascending | descending | few_distinct (| smooth for images)
    #[serde(default = "default_data")]
    pub data: String,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Simulate a device that binds at most this many bytes per binding.
    #[serde(default)]
    pub binding_cap_bytes: Option<u64>,
    #[serde(flatten)]
    pub extra: toml::Table,
}

impl CaseSpec {
    /// Fail on any kernel-specific key outside `known` (catches typos in specs).
    pub fn allow(&self, known: &[&str]) -> Result<()> {
        for k in self.extra.keys() {
            if !known.contains(&k.as_str()) {
                return Err(Error::InvalidArgument(format!(
                    "case '{}': unknown key '{k}' (known: {known:?})",
                    self.name
                )));
            }
        }
        Ok(())
    }

    pub fn u32_or(&self, key: &str, default: u32) -> Result<u32> {
        match self.extra.get(key) {
            None => Ok(default),
            Some(toml::Value::Integer(v)) if (0..=u32::MAX as i64).contains(v) => Ok(*v as u32),
            Some(v) => Err(Error::InvalidArgument(format!(
                "case '{}': {key} = {v} is not a u32",
                self.name
            ))),
        }
    }

    pub fn f64_or(&self, key: &str, default: f64) -> Result<f64> {
        match self.extra.get(key) {
            None => Ok(default),
            Some(toml::Value::Float(v)) => Ok(*v),
            Some(toml::Value::Integer(v)) => Ok(*v as f64),
            Some(v) => Err(Error::InvalidArgument(format!(
                "case '{}': {key} = {v} is not a number",
                self.name
            ))),
        }
    }

    pub fn str_or<'a>(&'a self, key: &str, default: &'a str) -> Result<&'a str> {
        match self.extra.get(key) {
            None => Ok(default),
            Some(toml::Value::String(v)) => Ok(v),
            Some(v) => Err(Error::InvalidArgument(format!(
                "case '{}': {key} = {v} is not a string",
                self.name
            ))),
        }
    }

    pub fn strings(&self, key: &str) -> Result<Option<Vec<String>>> {
        match self.extra.get(key) {
            None => Ok(None),
            Some(toml::Value::Array(a)) => a
                .iter()
                .map(|v| v.as_str().map(str::to_string))
                .collect::<Option<Vec<_>>>()
                .map(Some)
                .ok_or_else(|| {
                    Error::InvalidArgument(format!("case '{}': {key} must be strings", self.name))
                }),
            Some(v) => Err(Error::InvalidArgument(format!(
                "case '{}': {key} = {v} is not a list",
                self.name
            ))),
        }
    }
}

fn default_data() -> String {
    "random".into()
}
fn default_seed() -> u64 {
    1
}

/// What a case did, for checking its coverage claims. The kernel's runner
/// fills `elements`, `compared`, `mismatch`, `extreme_share` and `verified`
/// from the data it actually ran; [`run_case`] fills `segments` and
/// `max_workgroups` from what the device was given.
#[derive(Debug, Clone, Default)]
pub struct CaseReport {
    pub elements: u64,
    pub compared: u64,
    /// The most binding segments any device array of the case was split into.
    pub segments: u64,
    pub max_workgroups: u64,
    pub mismatch: Option<String>,
    /// The share of the input at the kernel's extremes (each runner says
    /// what those are: 0 and the type's maximum for words and pixels, far
    /// from the origin for coordinates, ...), measured on the input itself.
    pub extreme_share: f64,
    /// Kernel-specific coverage the runner saw happen ("stability": keys
    /// with ties; "seams": faces whose samples cross the ±180° seam; ...).
    pub verified: Vec<&'static str>,
}

/// An `extreme_values` claim needs at least this share of extreme input.
pub const EXTREME_SHARE: f64 = 0.1;

/// The share of `items` for which `extreme` holds (0 for none).
pub fn share_of<T>(items: &[T], extreme: impl Fn(&T) -> bool) -> f64 {
    if items.is_empty() {
        return 0.0;
    }
    items.iter().filter(|x| extreme(x)).count() as f64 / items.len() as f64
}

/// The share of words at 0 or u32::MAX.
pub fn extreme_words(words: &[u32]) -> f64 {
    share_of(words, |&w| w == 0 || w == u32::MAX)
}

/// The share of RGBA channels at 0 or 255.
pub fn extreme_channels(pixels: &[u32]) -> f64 {
    let channels: Vec<u8> = pixels.iter().flat_map(|p| p.to_le_bytes()).collect();
    share_of(&channels, |&c| c == 0 || c == 255)
}

pub fn spec_dir(root: &Path) -> PathBuf {
    root.join("kernels-spec")
}

/// A spec, with the workgroup sizes of its shader (`root/spec.shader`,
/// where `root` is the folder above `kernels-spec/`). A shader that does not
/// parse leaves them empty; [`check_spec_against_shader`] reports it.
pub fn load_spec(path: &Path) -> Result<KernelSpec> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut spec: KernelSpec = toml::from_str(&text)
        .map_err(|e| Error::bad_file(path, format!("invalid kernel spec: {e}")))?;
    let root = path
        .parent()
        .and_then(Path::parent)
        .unwrap_or(Path::new("."));
    if let Ok(source) = shader_as_compiled(root, &spec.shader) {
        if let Ok((module, _)) = validate_wgsl(&source) {
            spec.workgroup_sizes = module
                .entry_points
                .iter()
                .filter(|e| e.stage == naga::ShaderStage::Compute)
                .map(|e| e.workgroup_size.iter().map(|&d| d as u64).product())
                .collect();
        }
    }
    Ok(spec)
}

/// Every spec under `root/kernels-spec`, sorted by name.
pub fn load_all_specs(root: &Path) -> Result<Vec<KernelSpec>> {
    let dir = spec_dir(root);
    let mut specs = Vec::new();
    for entry in std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
        let path = entry.map_err(|e| Error::io(&dir, e))?.path();
        if path.extension().is_some_and(|e| e == "toml") {
            specs.push(load_spec(&path)?);
        }
    }
    specs.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(specs)
}

/// Static checks: names agree, the host file exists, the shader validates and
/// every compute entry point's layout can be reflected, and the required
/// categories are claimed. Returns a list of problems (empty when sound).
pub fn check_spec_against_shader(root: &Path, spec: &KernelSpec) -> Vec<String> {
    let mut problems = Vec::new();
    let expected_shader = format!("shaders/{}.wgsl", spec.name);
    if spec.shader != expected_shader {
        problems.push(format!(
            "{}: shader should be {expected_shader}, is {}",
            spec.name, spec.shader
        ));
    }
    if !root.join(&spec.host).exists() {
        problems.push(format!("{}: host {} does not exist", spec.name, spec.host));
    }
    let source = match shader_as_compiled(root, &spec.shader) {
        Ok(s) => s,
        Err(e) => {
            problems.push(format!("{}: cannot read {}: {e}", spec.name, spec.shader));
            return problems;
        }
    };
    let (module, _) = match validate_wgsl(&source) {
        Ok(v) => v,
        Err(e) => {
            problems.push(format!("{}: {e}", spec.shader));
            return problems;
        }
    };
    let mut entries = 0;
    for ep in module.entry_points.iter() {
        if ep.stage != naga::ShaderStage::Compute {
            continue;
        }
        entries += 1;
        // The layout every dispatch will use must be derivable.
        if let Err(e) = crate::gpu::reflect(&spec.name, &source, &ep.name) {
            problems.push(format!("{}::{}: {e}", spec.name, ep.name));
        }
    }
    if entries == 0 {
        problems.push(format!(
            "{}: the shader has no compute entry point",
            spec.name
        ));
    }
    let claimed: BTreeSet<&str> = spec
        .cases
        .iter()
        .flat_map(|c| c.covers.iter().map(String::as_str))
        .collect();
    let mut required: Vec<&str> = REQUIRED_COVERAGE.to_vec();
    if spec.segmented {
        required.push("over_one_binding");
    }
    for r in required {
        let exempt = spec
            .exempt
            .iter()
            .any(|e| e.category == r && e.why.len() > 20);
        if !claimed.contains(r) && !exempt {
            problems.push(format!("{}: no case covers '{r}'", spec.name));
        }
    }
    problems
}

/// Parse and validate WGSL with naga.
/// A shader's source as the device compiles it: `shaders/common.wgsl`
/// prepended (what build.rs puts in `kernels::wgsl::NAME::SOURCE`), read
/// from `root` so a spec check sees the files on disk.
pub fn shader_as_compiled(root: &Path, shader: &str) -> std::io::Result<String> {
    let common = std::fs::read_to_string(root.join("shaders/common.wgsl"))?;
    Ok(common + &std::fs::read_to_string(root.join(shader))?)
}

pub fn validate_wgsl(
    source: &str,
) -> std::result::Result<(naga::Module, naga::valid::ModuleInfo), String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string(source))?;
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .map_err(|e| e.emit_to_string(source))?;
    Ok((module, info))
}

/// GPU contexts by binding cap, opened once per run.
#[derive(Default)]
pub struct Contexts {
    by_cap: HashMap<Option<u64>, Arc<GpuContext>>,
}

impl Contexts {
    pub fn get(&mut self, cap: Option<u64>) -> Result<Arc<GpuContext>> {
        if let Some(c) = self.by_cap.get(&cap) {
            return Ok(c.clone());
        }
        let ctx = Arc::new(GpuContext::new(GpuOptions {
            binding_cap_bytes: cap,
            sentinel: Some(SENTINEL),
            adapter_name: None,
            fail_allocations_after: None,
            profile: false,
        })?);
        self.by_cap.insert(cap, ctx.clone());
        Ok(ctx)
    }
}

/// Runs one case of a kernel on a device and compares it with the reference.
pub type Runner = fn(&Arc<GpuContext>, &KernelSpec, &CaseSpec) -> Result<CaseReport>;

/// Every kernel's case runner, by the `name` of its spec.
pub const RUNNERS: &[(&str, Runner)] = &[
    ("prefix_sum", |ctx, _, case| case_prefix_sum(ctx, case)),
    ("compact", |ctx, _, case| case_compact(ctx, case)),
    ("radix_sort", |ctx, _, case| case_radix_sort(ctx, case)),
    ("erp_cubemap", case_erp_cubemap),
    ("cubemap_erp", case_cubemap_erp),
    ("prism", |ctx, _, case| {
        prism::cases::conformance_case(ctx, case)
    }),
    ("voxel_grid", |ctx, _, case| {
        voxel_grid::cases::conformance_case(ctx, case)
    }),
    ("icp", |ctx, _, case| {
        icp::cases::conformance_case(ctx, case)
    }),
    ("fpfh", |ctx, _, case| {
        fpfh::cases::conformance_case(ctx, case)
    }),
    ("fpfh_match", |ctx, _, case| {
        fpfh_match::cases::conformance_case(ctx, case)
    }),
    ("colorize", |ctx, _, case| {
        colorize::cases::conformance_case(ctx, case)
    }),
    ("orb_select", |ctx, _, case| {
        orb_select::cases::conformance_case(ctx, case)
    }),
    ("orb_fast", |ctx, _, case| {
        orb_fast::cases::conformance_case(ctx, case)
    }),
    ("orb_describe", |ctx, _, case| {
        orb_describe::cases::conformance_case(ctx, case)
    }),
    ("orb_match", |ctx, _, case| {
        orb_match::cases::conformance_case(ctx, case)
    }),
    ("orb_pyramid", |ctx, spec, case| {
        orb_pyramid::cases::conformance_case(ctx, spec, case)
    }),
    ("splat_project_fwd", |ctx, _, case| {
        super::splat_project_fwd::cases::conformance_case(ctx, case)
    }),
    ("splat_project_bwd", |ctx, _, case| {
        super::splat_project_bwd::cases::conformance_case(ctx, case)
    }),
    ("splat_intersect", |ctx, _, case| {
        splat_intersect::cases::conformance_case(ctx, case)
    }),
    ("splat_raster_fwd", |ctx, _, case| {
        splat_raster_fwd::cases::conformance_case(ctx, case)
    }),
    ("splat_raster_bwd", |ctx, _, case| {
        splat_raster_bwd::cases::conformance_case(ctx, case)
    }),
    ("splat_depth_loss", |ctx, _, case| {
        super::splat_depth_loss::cases::conformance_case(ctx, case)
    }),
    ("splat_loss", |ctx, _, case| {
        splat_loss::cases::conformance_case(ctx, case)
    }),
    ("splat_adam", |ctx, _, case| {
        splat_adam::cases::conformance_case(ctx, case)
    }),
    ("splat_densify", |ctx, _, case| {
        super::splat_densify::cases::conformance_case(ctx, case)
    }),
    ("splat_densify_stats", |ctx, _, case| {
        super::splat_densify_stats::cases::conformance_case(ctx, case)
    }),
];

/// Run one case and check its coverage claims. `Err` is a failure message.
pub fn run_case(
    contexts: &mut Contexts,
    spec: &KernelSpec,
    case: &CaseSpec,
) -> std::result::Result<CaseReport, String> {
    let ctx = contexts
        .get(case.binding_cap_bytes)
        .map_err(|e| e.to_string())?;
    ctx.traffic_counters().reset_watermarks();
    let runner = RUNNERS
        .iter()
        .find(|(name, _)| *name == spec.name)
        .map(|(_, run)| run)
        .ok_or_else(|| format!("no conformance runner for kernel '{}'", spec.name))?;
    let mut report =
        runner(&ctx, spec, case).map_err(|e| format!("{}/{}: {e}", spec.name, case.name))?;
    report.max_workgroups = ctx.traffic_counters().max_groups();
    report.segments = ctx.traffic_counters().max_segments();
    if let Some(m) = &report.mismatch {
        return Err(format!("{}/{}: {m}", spec.name, case.name));
    }
    // Invocations per workgroup of each entry point, from the shader.
    let sizes: BTreeSet<u64> = spec.workgroup_sizes.iter().copied().collect();
    if sizes.is_empty() {
        return Err(format!(
            "{}: no workgroup sizes (does {} parse?)",
            spec.name, spec.shader
        ));
    }
    for claim in &case.covers {
        let ok = match claim.as_str() {
            "empty" => report.elements == 0,
            "one_element" => report.elements == 1,
            "non_multiple_of_workgroup" => sizes
                .iter()
                .all(|&wg| report.elements > wg && report.elements % wg != 0),
            "over_65535_workgroups" => report.max_workgroups > 65_535,
            "extreme_values" => report.extreme_share >= EXTREME_SHARE,
            "over_one_binding" => report.segments > 1,
            other if report.verified.contains(&other) => true,
            "stability" | "seams" | "filter" | "occlusion" => false,
            other => {
                return Err(format!(
                    "{}/{}: unknown coverage '{other}'",
                    spec.name, case.name
                ))
            }
        };
        if !ok {
            return Err(format!(
                "{}/{}: claims '{claim}' but did not exercise it ({report:?})",
                spec.name, case.name
            ));
        }
    }
    Ok(report)
}

// ---------- inputs ----------

/// Deterministic xorshift64* words.
pub fn random_words(n: u64, seed: u64) -> Vec<u32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 32) as u32
        })
        .collect()
}

pub fn case_words(case: &CaseSpec) -> std::result::Result<Vec<u32>, String> {
    let n = case.n;
    Ok(match case.data.as_str() {
        "random" => random_words(n, case.seed),
        "zeros" => vec![0; n as usize],
        "max" => vec![u32::MAX; n as usize],
        "extremes" => {
            let pool = [0, 1, u32::MAX, u32::MAX - 1, 0x8000_0000, 0x7FFF_FFFF];
            random_words(n, case.seed)
                .iter()
                .map(|r| pool[(*r % 6) as usize])
                .collect()
        }
        "ascending" => (0..n as u32).collect(),
        "descending" => (0..n as u32).rev().collect(),
        "few_distinct" => random_words(n, case.seed).iter().map(|r| r % 4).collect(),
        other => return Err(format!("unknown data '{other}'")),
    })
}

fn first_difference(got: &[u32], want: &[u32]) -> Option<String> {
    if got.len() != want.len() {
        return Some(format!("length {} != reference {}", got.len(), want.len()));
    }
    got.iter()
        .zip(want)
        .position(|(a, b)| a != b)
        .map(|i| format!("element {i}: gpu {:#x} != reference {:#x}", got[i], want[i]))
}

/// Whether two keys are equal.
fn has_ties(keys: &[u32]) -> bool {
    let mut sorted = keys.to_vec();
    sorted.sort_unstable();
    sorted.windows(2).any(|w| w[0] == w[1])
}

// ---------- per-kernel cases ----------

fn case_prefix_sum(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
    let values = case_words(case).map_err(Error::InvalidArgument)?;
    case.allow(&["mode", "items"])?;
    let mode = match case.str_or("mode", "raw")? {
        "raw" => prefix_sum::ScanMode::Raw,
        "predicate" => prefix_sum::ScanMode::Predicate,
        m => return Err(Error::InvalidArgument(format!("mode '{m}'"))),
    };
    let items = case.u32_or("items", prefix_sum::DEFAULT_ITEMS)?;
    let (got, total) =
        prefix_sum::exclusive_scan_with(&Compute::Gpu(ctx.clone()), &values, mode, items)?;
    let (want, want_total) = prefix_sum::exclusive_scan_reference(&values, mode);
    let mut mismatch = first_difference(&got, &want);
    if mismatch.is_none() && total != want_total {
        mismatch = Some(format!("total {total} != reference {want_total}"));
    }
    Ok(CaseReport {
        elements: case.n,
        compared: want.len() as u64,
        mismatch,
        extreme_share: extreme_words(&values),
        ..Default::default()
    })
}

fn case_compact(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
    let values = case_words(case).map_err(Error::InvalidArgument)?;
    case.allow(&["keep"])?;
    let keep = case.f64_or("keep", 0.5)?;
    let threshold = (keep * u32::MAX as f64) as u32;
    let flags: Vec<u32> = random_words(case.n, case.seed ^ 0xF1A6)
        .iter()
        .map(|&r| {
            if keep >= 1.0 || r < threshold {
                r | 1
            } else {
                0
            }
        })
        .collect();
    let gpu = Compute::Gpu(ctx.clone());
    let got = compact::compact(&gpu, &values, &flags)?;
    let want = compact::compact_reference(&values, &flags);
    let mut mismatch = first_difference(&got, &want);
    if mismatch.is_none() {
        let got_idx = compact::compact_indices(&gpu, &flags)?;
        mismatch = first_difference(&got_idx, &compact::compact_indices_reference(&flags))
            .map(|m| format!("global_from_compact: {m}"));
    }
    Ok(CaseReport {
        elements: case.n,
        compared: want.len() as u64,
        mismatch,
        extreme_share: extreme_words(&values),
        ..Default::default()
    })
}

fn case_radix_sort(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
    case.allow(&["key_bits", "tiles"])?;
    let keys = case_words(case).map_err(Error::InvalidArgument)?;
    // Values are the original positions, so any instability shows.
    let values: Vec<u32> = (0..case.n as u32).collect();
    let options = radix_sort::SortOptions {
        key_bits: case.u32_or("key_bits", 32)?,
        tiles: case.u32_or("tiles", radix_sort::DEFAULT_TILES)?,
    };
    let (gk, gv) = radix_sort::sort_pairs(&Compute::Gpu(ctx.clone()), &keys, &values, options)?;
    let (wk, wv) = radix_sort::sort_pairs_reference(&keys, &values, options);
    let mismatch = first_difference(&gk, &wk)
        .map(|m| format!("keys: {m}"))
        .or_else(|| first_difference(&gv, &wv).map(|m| format!("values (stability): {m}")));
    Ok(CaseReport {
        elements: case.n,
        compared: wk.len() as u64,
        mismatch,
        extreme_share: extreme_words(&keys),
        // Equal keys must keep their order: only ties can show instability.
        verified: if has_ties(&keys) {
            vec!["stability"]
        } else {
            Vec::new()
        },
        ..Default::default()
    })
}

fn filter_of(case: &CaseSpec) -> Result<erp_cubemap::Filter> {
    match case.str_or("filter", "bilinear")? {
        "bilinear" => Ok(erp_cubemap::Filter::Bilinear),
        "nearest" => Ok(erp_cubemap::Filter::Nearest),
        f => Err(Error::InvalidArgument(format!("filter '{f}'"))),
    }
}

/// Test images: random RGBA, a smooth field, or 0/255 extremes.
pub fn case_image(width: u32, height: u32, data: &str, seed: u64) -> Result<PackedImage> {
    Ok(match data {
        "random" => {
            let words = random_words(width as u64 * height as u64, seed);
            PackedImage::new(
                width,
                height,
                words.iter().map(|w| w | 0xFF00_0000).collect(),
            )
        }
        // Smooth on the sphere (low-order polynomials of the pixel's ERP ray),
        // so it has no seam at the ±180° meridian and no singularity at the poles.
        "smooth" => PackedImage::from_fn(width, height, |x, y| {
            let d = crate::geometry::erp::ray_from_pixel(x as f64, y as f64, width, height);
            let r = 128.0 + 90.0 * d.x + 25.0 * d.y * d.z;
            let g = 128.0 + 80.0 * d.z - 30.0 * d.x * d.y;
            let b = 128.0 - 100.0 * d.y + 20.0 * (d.x * d.x - d.z * d.z);
            [r as u8, g as u8, b as u8, 255]
        }),
        "extremes" | "max" => PackedImage::from_fn(width, height, |x, y| {
            if (x + y) % 2 == 0 {
                [0, 0, 0, 0]
            } else {
                [255, 255, 255, 255]
            }
        }),
        other => {
            return Err(Error::InvalidArgument(format!(
                "unknown image data '{other}'"
            )))
        }
    })
}

/// Max per-channel difference over the pixels `include` accepts, and where.
fn image_difference(
    got: &PackedImage,
    want: &PackedImage,
    mut include: impl FnMut(u32, u32) -> bool,
) -> (u32, Option<(u32, u32)>, u64) {
    let mut worst = 0;
    let mut at = None;
    let mut compared = 0;
    for y in 0..want.height {
        for x in 0..want.width {
            if !include(x, y) {
                continue;
            }
            compared += 1;
            let i = (y * want.width + x) as usize;
            let (a, b) = (unpack(got.pixels[i]), unpack(want.pixels[i]));
            let d = (0..4)
                .map(|c| (a[c] as i32 - b[c] as i32).unsigned_abs())
                .max()
                .unwrap_or(0);
            if d > worst {
                worst = d;
                at = Some((x, y));
            }
        }
    }
    (worst, at, compared)
}

/// A nearest-neighbour sample within this many pixels of a rounding
/// boundary may round either way on two correct f32 implementations.
const NEAREST_TIE_EPS: f32 = 1e-2;

fn near_half(x: f32) -> bool {
    let f = (x + 0.5) - (x + 0.5).floor();
    !(NEAREST_TIE_EPS..=1.0 - NEAREST_TIE_EPS).contains(&f)
}

fn case_erp_cubemap(
    ctx: &Arc<GpuContext>,
    spec: &KernelSpec,
    case: &CaseSpec,
) -> Result<CaseReport> {
    case.allow(&["erp_width", "face_size", "filter", "faces"])?;
    let w = case.u32_or("erp_width", 64)?;
    let size = case.u32_or("face_size", w / 4)?;
    let filter = filter_of(case)?;
    let erp = case_image(w, w / 2, &case.data, case.seed)?;
    let which: Vec<Face> = match &case.strings("faces")? {
        None => Face::ALL.to_vec(),
        Some(names) => names
            .iter()
            .map(|n| Face::ALL.into_iter().find(|f| f.letter() == n))
            .collect::<Option<_>>()
            .ok_or_else(|| Error::InvalidArgument(format!("faces {names:?}")))?,
    };
    let got = erp_cubemap::erp_to_faces_gpu(ctx, &erp, &which, size, filter)?;
    // Seams: some sample's taps wrap around the ±180° meridian.
    let wraps = which.iter().any(|&face| {
        (0..size * size).any(|p| {
            let (u, _) = erp_cubemap::face_pixel_source(w, w / 2, face, size, p % size, p / size);
            u < 0.0 || u.floor() >= (w - 1) as f32
        })
    });
    let mut verified = Vec::new();
    if wraps && w > 2 {
        verified.push("seams");
    }
    if filter != erp_cubemap::Filter::Bilinear {
        verified.push("filter");
    }
    let mut report = CaseReport {
        elements: size as u64 * size as u64 * which.len() as u64,
        extreme_share: extreme_channels(&erp.pixels),
        verified,
        ..Default::default()
    };
    for (face, img) in which.iter().zip(&got) {
        let want = erp_cubemap::erp_to_face_reference(&erp, *face, size, filter);
        let (worst, at, compared) = image_difference(img, &want, |i, j| {
            filter == erp_cubemap::Filter::Bilinear || {
                let (u, v) = erp_cubemap::face_pixel_source(w, w / 2, *face, size, i, j);
                !near_half(u) && !near_half(v)
            }
        });
        report.compared += compared;
        if worst > spec.tolerance.max_abs {
            report.mismatch = Some(format!(
                "face {}: max channel difference {worst} > {} at pixel {at:?}",
                face.letter(),
                spec.tolerance.max_abs
            ));
            break;
        }
    }
    Ok(report)
}

fn case_cubemap_erp(
    ctx: &Arc<GpuContext>,
    spec: &KernelSpec,
    case: &CaseSpec,
) -> Result<CaseReport> {
    case.allow(&["erp_width", "face_size", "filter"])?;
    let w = case.u32_or("erp_width", 64)?;
    let h = w / 2;
    let size = case.u32_or("face_size", 16)?;
    let filter = filter_of(case)?;
    let faces: Vec<PackedImage> = (0..6)
        .map(|k| case_image(size, size, &case.data, case.seed + k))
        .collect::<Result<_>>()?;
    let got = cubemap_erp::cubemap_to_erp_gpu(ctx, &faces, w, h, filter)?;
    let want = cubemap_erp::cubemap_to_erp_reference(&faces, w, h, filter)?;
    // Seams: some compared pixel samples within a texel of a cube edge.
    let mut near_edge = false;
    let (worst, at, compared) = image_difference(&got, &want, |x, y| {
        let (_, u, v, margin) = cubemap_erp::erp_pixel_source(w, h, size, x, y);
        let edge = (size as f32 - 2.0).max(0.0);
        near_edge |= margin > 1e-5 && (u < 1.0 || v < 1.0 || u > edge || v > edge);
        // On a cube edge either face is right; with nearest, so is either pixel.
        margin > 1e-5
            && (filter == erp_cubemap::Filter::Bilinear || (!near_half(u) && !near_half(v)))
    });
    let mismatch = (worst > spec.tolerance.max_abs).then(|| {
        format!(
            "max channel difference {worst} > {} at pixel {at:?}",
            spec.tolerance.max_abs
        )
    });
    let mut verified = Vec::new();
    if near_edge && size > 2 {
        verified.push("seams");
    }
    if filter != erp_cubemap::Filter::Bilinear {
        verified.push("filter");
    }
    let pixels: Vec<u32> = faces
        .iter()
        .flat_map(|f| f.pixels.iter().copied())
        .collect();
    Ok(CaseReport {
        elements: w as u64 * h as u64,
        compared,
        mismatch,
        extreme_share: extreme_channels(&pixels),
        verified,
        ..Default::default()
    })
}

/// Used by tests: a segmented upload round-trips through the device.
pub fn segmented_round_trip(ctx: &GpuContext, words: &[u32]) -> Result<Vec<u32>> {
    SegmentedBuffer::from_words(ctx, "round trip", words)?.to_words(ctx)
}
