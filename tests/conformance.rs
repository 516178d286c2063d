//! Walks `kernels-spec/` and `shaders/`: every shader has a spec and every
//! spec a shader; each spec agrees with naga's reflection of its shader; and
//! every case runs on the GPU adapter against the CPU reference.
//!
//! Without an adapter the GPU half is skipped with a visible message, unless
//! OMNISPLAT_REQUIRE_GPU=1 (set by .ci/run), which turns that into a failure.

use std::collections::BTreeSet;
use std::path::Path;

use omnisplat::kernels::conformance::{self, Contexts};
use omnisplat::Error;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn names_in(dir: &str, ext: &str) -> BTreeSet<String> {
    std::fs::read_dir(root().join(dir))
        .unwrap()
        .filter_map(|e| {
            let p = e.unwrap().path();
            (p.extension()? == ext).then(|| p.file_stem().unwrap().to_string_lossy().into_owned())
        })
        .collect()
}

#[test]
fn every_shader_has_a_spec_and_every_spec_a_shader() {
    // common.wgsl is the helper module prepended to every kernel, not a kernel.
    let mut shaders = names_in("shaders", "wgsl");
    assert!(shaders.remove("common"), "shaders/common.wgsl exists");
    // It has no spec because it launches nothing: its helpers run (and are
    // checked) inside every kernel's conformance cases.
    let common = std::fs::read_to_string(root().join("shaders/common.wgsl")).unwrap();
    assert!(
        !common.contains("@compute"),
        "shaders/common.wgsl declares an entry point: make it a kernel with its own spec"
    );
    let compiled: BTreeSet<String> = omnisplat::kernels::wgsl::SHADERS
        .iter()
        .map(|(n, _)| n.to_string())
        .collect();
    assert_eq!(
        compiled, shaders,
        "build.rs generated an interface for each shader"
    );
    let specs = names_in("kernels-spec", "toml");
    assert!(!shaders.is_empty());
    let no_spec: Vec<_> = shaders.difference(&specs).collect();
    let no_shader: Vec<_> = specs.difference(&shaders).collect();
    assert!(
        no_spec.is_empty(),
        "shaders without kernels-spec/NAME.toml: {no_spec:?}"
    );
    assert!(
        no_shader.is_empty(),
        "specs without shaders/NAME.wgsl: {no_shader:?}"
    );
}

#[test]
fn every_wgsl_file_validates_with_naga() {
    // The helpers alone, then each kernel as the device compiles it.
    let common = std::fs::read_to_string(root().join("shaders/common.wgsl")).unwrap();
    if let Err(e) = conformance::validate_wgsl(&common) {
        panic!("shaders/common.wgsl:\n{e}");
    }
    for name in names_in("shaders", "wgsl")
        .into_iter()
        .filter(|n| n != "common")
    {
        let shader = format!("shaders/{name}.wgsl");
        let source = conformance::shader_as_compiled(root(), &shader).unwrap();
        assert_eq!(
            omnisplat::kernels::wgsl::source(&name),
            Some(source.as_str())
        );
        if let Err(e) = conformance::validate_wgsl(&source) {
            panic!("{shader} (after shaders/common.wgsl):\n{e}");
        }
    }
}

#[test]
fn specs_match_their_shaders() {
    let specs = conformance::load_all_specs(root()).unwrap();
    let mut problems = Vec::new();
    for spec in &specs {
        assert!(!spec.cases.is_empty(), "{} has no cases", spec.name);
        problems.extend(conformance::check_spec_against_shader(root(), spec));
    }
    assert!(
        problems.is_empty(),
        "spec problems:\n{}",
        problems.join("\n")
    );
}

#[test]
fn a_spec_that_drifts_from_its_shader_is_caught() {
    // The checker itself must be able to fail: break a copy of a real spec.
    let mut spec = conformance::load_spec(&root().join("kernels-spec/prefix_sum.toml")).unwrap();
    assert!(
        !spec.workgroup_sizes.is_empty(),
        "sizes come from the shader"
    );
    spec.host = "src/kernels/no_such_file.rs".into();
    spec.cases
        .retain(|c| !c.covers.iter().any(|k| k == "empty"));
    let problems = conformance::check_spec_against_shader(root(), &spec);
    assert!(
        problems.iter().any(|p| p.contains("no_such_file")),
        "{problems:?}"
    );
    assert!(
        problems.iter().any(|p| p.contains("'empty'")),
        "{problems:?}"
    );
    spec.shader = "shaders/radix_sort.wgsl".into();
    let problems = conformance::check_spec_against_shader(root(), &spec);
    assert!(
        problems.iter().any(|p| p.contains("shader should be")),
        "{problems:?}"
    );
}

fn gpu_required() -> bool {
    std::env::var("OMNISPLAT_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

#[test]
fn every_case_matches_the_cpu_reference_on_the_gpu() {
    let specs = conformance::load_all_specs(root()).unwrap();
    let mut contexts = Contexts::default();
    match contexts.get(None) {
        Ok(ctx) => eprintln!(
            "conformance on {} ({}, software: {})",
            ctx.report().name,
            ctx.report().backend,
            ctx.report().software
        ),
        Err(Error::NoAdapter(why)) if !gpu_required() => {
            eprintln!("SKIPPED: GPU conformance, no adapter ({why}); set OMNISPLAT_REQUIRE_GPU=1 to fail instead");
            return;
        }
        Err(e) => panic!("GPU adapter required (OMNISPLAT_REQUIRE_GPU=1) but: {e}"),
    }
    let only = std::env::var("OMNISPLAT_CONFORMANCE_ONLY").ok();
    let mut failures = Vec::new();
    let mut ran = 0;
    for spec in &specs {
        if only.as_deref().is_some_and(|o| o != spec.name) {
            continue;
        }
        for case in &spec.cases {
            let t = std::time::Instant::now();
            match conformance::run_case(&mut contexts, spec, case) {
                Ok(r) => eprintln!(
                    "  ok   {}/{}: {} elements, {} compared, {} segment(s), max {} workgroups/dispatch, {:.2?}",
                    spec.name,
                    case.name,
                    r.elements,
                    r.compared,
                    r.segments,
                    r.max_workgroups,
                    t.elapsed()
                ),
                Err(e) => {
                    eprintln!("  FAIL {e}");
                    failures.push(e);
                }
            }
            ran += 1;
        }
    }
    assert!(ran > 0, "no conformance case ran");
    assert!(
        failures.is_empty(),
        "{} conformance failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// A case cannot claim coverage its run did not show: each claim is checked
/// from the data and the dispatches (random words are not extreme values, a
/// small array is one binding, a workgroup-multiple size is not a
/// non-multiple, a scan has no ties to keep stable).
#[test]
fn claims_the_run_did_not_show_are_refused() {
    let mut contexts = Contexts::default();
    match contexts.get(None) {
        Ok(_) => {}
        Err(Error::NoAdapter(why)) if !gpu_required() => {
            eprintln!("SKIPPED: coverage claims, no adapter ({why}); set OMNISPLAT_REQUIRE_GPU=1 to fail instead");
            return;
        }
        Err(e) => panic!("GPU adapter required (OMNISPLAT_REQUIRE_GPU=1) but: {e}"),
    }
    let spec = conformance::load_spec(&root().join("kernels-spec/prefix_sum.toml")).unwrap();
    let mut case = spec.cases[0].clone();
    case.data = "random".into();
    case.n = 1000;
    for (claim, n) in [
        ("extreme_values", 1000),
        ("over_one_binding", 1000),
        ("non_multiple_of_workgroup", 1024),
        ("stability", 1000),
        ("seams", 1000),
    ] {
        case.n = n;
        case.covers = vec![claim.into()];
        let err = conformance::run_case(&mut contexts, &spec, &case)
            .expect_err(&format!("a random scan of {n} must not pass as '{claim}'"));
        assert!(err.contains(claim), "{err}");
    }
    // The same case with honest claims passes.
    case.n = 1000;
    case.covers = vec!["non_multiple_of_workgroup".into()];
    conformance::run_case(&mut contexts, &spec, &case).unwrap();
}

#[test]
fn every_spec_has_a_runner_and_every_runner_a_spec() {
    let specs: std::collections::BTreeSet<String> = conformance::load_all_specs(root())
        .unwrap()
        .into_iter()
        .map(|s| s.name)
        .collect();
    let runners: std::collections::BTreeSet<String> = conformance::RUNNERS
        .iter()
        .map(|(n, _)| n.to_string())
        .collect();
    assert_eq!(specs, runners);
}
