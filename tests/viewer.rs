//! `omnisplat view`: the served set, its security (one test per rule of
//! issue 15), bad input, port choice, the layers derived from a run folder,
//! and the page itself in headless Chromium (Debian `chromium`, installed by
//! `.ci/setup`; without it the test prints SKIPPED, unless
//! OMNISPLAT_REQUIRE_BROWSER=1, set by `.ci/run`, makes that a failure).

use std::io::{BufRead, Read, Write};
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use glam::{DQuat, DVec3};
use omnisplat::align::gate::{Alignment, Decision};
use omnisplat::geometry::pose::Se3;
use omnisplat::geometry::similarity::Sim3;
use omnisplat::io::colmap;
use omnisplat::io::gaussian_ply::rgb_to_sh_dc;
use omnisplat::splat::types::SH_REST;
use omnisplat::splat::{Gaussians, Model};
use omnisplat::viewer::{host_warning, Port, ServeOptions, Server, Site};

// ---------------------------------------------------------------- fixtures

/// Gaussians of one colour each: (centre, colour, scale).
fn model(parts: &[([f32; 3], [u8; 3], f32)]) -> Model {
    let n = parts.len();
    Model {
        sh_degree: 3,
        gaussians: Gaussians {
            means: parts.iter().map(|p| p.0).collect(),
            log_scales: parts.iter().map(|p| [p.2.ln(); 3]).collect(),
            quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
            // Opacity 0.99: each Gaussian shows its own colour.
            opacity_logits: vec![(0.99f32 / 0.01).ln(); n],
            sh_dc: parts.iter().map(|p| rgb_to_sh_dc(p.1)).collect(),
            sh_rest: vec![0.0; n * SH_REST],
        },
    }
}

const RED: [u8; 3] = [230, 40, 30];
const GREEN: [u8; 3] = [30, 220, 40];
const BLUE: [u8; 3] = [40, 60, 230];
const YELLOW: [u8; 3] = [230, 220, 30];

/// The browser test's splat, in the model frame (x right, y down): a red
/// cluster at the centre, green above it, blue below, yellow to the right
/// and blue again to the left (so the bounds stay centred on the red).
fn tiny_splat() -> Model {
    let mut parts = Vec::new();
    for x in [-0.2, 0.0, 0.2] {
        for y in [-0.2, 0.0, 0.2] {
            parts.push(([x, y, 0.0], RED, 0.2));
        }
    }
    parts.push(([0.0, -1.2, 0.0], GREEN, 0.2));
    parts.push(([0.0, 1.2, 0.0], BLUE, 0.2));
    parts.push(([1.2, 0.0, 0.0], YELLOW, 0.2));
    parts.push(([-1.2, 0.0, 0.0], BLUE, 0.2));
    model(&parts)
}

fn small(n: usize) -> Model {
    model(
        &(0..n)
            .map(|i| ([i as f32, 0.0, 1.0], [200, 100, 50], 0.1))
            .collect::<Vec<_>>(),
    )
}

fn write_model(path: &Path, m: &Model) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    m.write(path).unwrap();
}

/// The similarity the fake run's align stage "found".
fn world_from_sfm() -> Sim3 {
    Sim3 {
        scale: 2.0,
        rotation: DQuat::from_rotation_z(0.4),
        translation: DVec3::new(10.0, -3.0, 1.0),
    }
}

/// Camera centres of the fake run's two images, in the model frame.
const CENTRES: [[f64; 3]; 2] = [[0.0, 0.0, -2.0], [0.5, 0.0, -2.0]];
/// LiDAR positions of the fake run, in the model frame.
const LIDAR_SFM: [[f64; 3]; 3] = [[0.0, 0.1, -2.0], [0.3, 0.1, -2.0], [0.6, 0.1, -2.0]];

/// A run folder as `omnisplat run` leaves it, in miniature: two trained
/// variants (ours_n10 at two checkpoints), their init clouds, the cameras,
/// the LiDAR trajectory and the alignment.
fn fake_run(run: &Path) {
    write_model(
        &run.join("train/vanilla/point_cloud/iteration_30/point_cloud.ply"),
        &small(2),
    );
    write_model(
        &run.join("train/ours_n10/point_cloud/iteration_7/point_cloud.ply"),
        &small(3),
    );
    write_model(
        &run.join("train/ours_n10/point_cloud/iteration_30/point_cloud.ply"),
        &small(4),
    );
    write_model(&run.join("fuse/ours_n10/init.ply"), &small(6));
    write_model(&run.join("fuse/vanilla/init.ply"), &small(5));

    let mut m = colmap::Model::default();
    m.cameras.insert(
        1,
        colmap::Camera {
            id: 1,
            model: colmap::CameraModel::Pinhole,
            width: 64,
            height: 48,
            params: vec![40.0, 40.0, 32.0, 24.0],
        },
    );
    for (i, c) in CENTRES.iter().enumerate() {
        let r = DQuat::from_rotation_y(0.1 * i as f64);
        // cam_from_world = (R, -R c).
        let t = -(r * DVec3::from_array(*c));
        m.images.insert(
            i as u32 + 1,
            colmap::Image {
                id: i as u32 + 1,
                camera_id: 1,
                name: format!("frame_{i:02}_F.png"),
                cam_from_world: Se3::new(r, t),
                points2d: vec![],
            },
        );
    }
    let sparse = run.join("fuse/ours_n10/sparse/0");
    std::fs::create_dir_all(&sparse).unwrap();
    colmap::write_binary(&sparse, &m).unwrap();

    let s = world_from_sfm();
    let poses: Vec<(i64, Se3)> = LIDAR_SFM
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let world = s.transform_point(DVec3::from_array(*p));
            (i as i64 * 100_000_000, Se3::new(DQuat::IDENTITY, world))
        })
        .collect();
    std::fs::create_dir_all(run.join("lidar-map")).unwrap();
    std::fs::write(
        run.join("lidar-map/trajectory.tum"),
        omnisplat::io::trajectory::to_tum(&poses),
    )
    .unwrap();
    std::fs::create_dir_all(run.join("align")).unwrap();
    let alignment = Alignment {
        world_from_sfm: s,
        decision: Decision::Icp,
        lidar_reinforcement: true,
        reason: "test".into(),
    };
    std::fs::write(
        run.join("align/alignment.json"),
        serde_json::to_vec(&alignment).unwrap(),
    )
    .unwrap();
}

/// A plain point cloud in ASCII PLY: x y z per vertex, nothing 3DGS.
const PLAIN_XYZ: &str =
    "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                         property float z\nend_header\n0 0 0\n1 0 0\n";

/// A coloured point cloud as scanners write it: binary, x y z and red
/// green blue, two points.
fn xyz_rgb_ply() -> Vec<u8> {
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n\
                  property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
                  property uchar blue\nend_header\n"
        .to_vec();
    for p in [[0.0f32, 1.0, 2.0], [3.0, 4.0, 5.0]] {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[255, 128, 0]);
    }
    b
}

fn loopback_any_port() -> ServeOptions {
    ServeOptions {
        host: IpAddr::V4(Ipv4Addr::LOCALHOST),
        port: Port::Exact(0),
    }
}

fn serve_ply(dir: &Path, m: &Model) -> (Server, PathBuf) {
    let ply = dir.join("splat.ply");
    m.write(&ply).unwrap();
    let server = Server::start(Site::open(&ply, None).unwrap(), &loopback_any_port()).unwrap();
    (server, ply)
}

// ------------------------------------------------------------ raw HTTP client

#[derive(Debug)]
struct Response {
    status: u16,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Response {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// Send `raw` as is (no client-side normalisation of the target) and read
/// the whole response (the server closes every connection).
fn exchange(addr: SocketAddr, raw: &str) -> Response {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s.write_all(raw.as_bytes()).unwrap();
    let mut bytes = Vec::new();
    s.read_to_end(&mut bytes).unwrap();
    let end = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no response head for {raw:?}: {bytes:?}"));
    let head = std::str::from_utf8(&bytes[..end]).unwrap();
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap();
    assert!(status_line.starts_with("HTTP/1.1 "), "{status_line}");
    let status = status_line[9..12].parse().unwrap();
    let headers = lines
        .map(|l| {
            let (k, v) = l.split_once(':').unwrap();
            (k.to_string(), v.trim().to_string())
        })
        .collect();
    Response {
        status,
        headers,
        body: bytes[end + 4..].to_vec(),
    }
}

fn request(server: &Server, method: &str, target: &str) -> Response {
    let host = format!("127.0.0.1:{}", server.addr().port());
    exchange(
        server.addr(),
        &format!("{method} {target} HTTP/1.1\r\nHost: {host}\r\nUser-Agent: test\r\n\r\n"),
    )
}

fn get(server: &Server, target: &str) -> Response {
    request(server, "GET", target)
}

fn assert_404(server: &Server, targets: &[&str], forbidden: &[u8]) {
    for t in targets {
        for method in ["GET", "HEAD"] {
            let r = request(server, method, t);
            assert_eq!(r.status, 404, "{method} {t}: {r:?}");
            if !forbidden.is_empty() {
                assert!(
                    !r.body.windows(forbidden.len()).any(|w| w == forbidden),
                    "{method} {t} leaked the file"
                );
            }
        }
    }
}

// ------------------------------------------------------------------ security

#[test]
fn binds_loopback_unless_host_is_given() {
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("s.ply");
    small(2).write(&ply).unwrap();
    let mut opts = ServeOptions::default();
    assert_eq!(opts.host, IpAddr::V4(Ipv4Addr::LOCALHOST));
    opts.port = Port::Exact(0);
    let server = Server::start(Site::open(&ply, None).unwrap(), &opts).unwrap();
    assert_eq!(server.addr().ip(), IpAddr::V4(Ipv4Addr::LOCALHOST));
    assert!(server.url().starts_with("http://127.0.0.1:"));
    assert!(host_warning(IpAddr::V4(Ipv4Addr::LOCALHOST)).is_none());
    let w = host_warning(IpAddr::V4(Ipv4Addr::UNSPECIFIED)).unwrap();
    assert!(w.starts_with("warning:") && w.contains("0.0.0.0"), "{w}");

    // The command line: --host binds that address and prints the warning.
    let mut child = Command::new(env!("CARGO_BIN_EXE_omnisplat"))
        .args(["view", "--host", "0.0.0.0", "--port", "0"])
        .arg(&ply)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let line = stdout.lines().next().unwrap().unwrap();
    let _ = child.kill();
    let _ = child.wait();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert!(line.contains("http://127.0.0.1:"), "{line}");
    assert!(
        stderr.contains("warning: serving on 0.0.0.0"),
        "no --host warning in: {stderr}"
    );
}

#[test]
fn serves_only_the_allow_list_with_types_and_lengths() {
    let dir = tempfile::tempdir().unwrap();
    let (server, ply) = serve_ply(dir.path(), &small(3));
    let ply_bytes = std::fs::read(&ply).unwrap();
    for (url, ty) in [
        ("/", "text/html; charset=utf-8"),
        ("/index.html", "text/html; charset=utf-8"),
        ("/viewer.js", "text/javascript; charset=utf-8"),
        ("/licenses.txt", "text/plain; charset=utf-8"),
        ("/api/scene.json", "application/json"),
        ("/files/splat.ply", "application/octet-stream"),
    ] {
        let r = get(&server, url);
        assert_eq!(r.status, 200, "{url}");
        assert_eq!(r.header("Content-Type"), Some(ty), "{url}");
        assert_eq!(
            r.header("Content-Length"),
            Some(r.body.len().to_string().as_str()),
            "{url}"
        );
        assert_eq!(r.header("Connection"), Some("close"));
        assert_eq!(r.header("X-Content-Type-Options"), Some("nosniff"));
        assert!(r.header("Date").is_some_and(|d| d.ends_with(" GMT")));
        // HEAD: the same head, no body.
        let h = request(&server, "HEAD", url);
        assert_eq!(h.status, 200);
        assert_eq!(h.header("Content-Length"), r.header("Content-Length"));
        assert!(h.body.is_empty(), "HEAD {url} sent a body");
    }
    assert_eq!(get(&server, "/files/splat.ply").body, ply_bytes);
    let index = String::from_utf8(get(&server, "/").body).unwrap();
    assert!(index.contains("/viewer.js"));
    let licences = String::from_utf8(get(&server, "/licenses.txt").body).unwrap();
    assert!(licences.contains("three.js") && licences.contains("Spark"));
    assert!(licences.matches("Permission is hereby granted").count() >= 3);
    let scene: serde_json::Value =
        serde_json::from_slice(&get(&server, "/api/scene.json").body).unwrap();
    assert_eq!(scene["splat"]["url"], "/files/splat.ply");
    assert_eq!(scene["splat"]["count"], 3);
    assert!(scene["error"].is_null());
    // A splat it can show: the page's model-error box is empty and hidden.
    assert!(index.contains(r#"<div id="model-error" hidden></div>"#));

    // No directory listing, nothing unlisted, the query ignored for routing.
    for t in [
        "/files/",
        "/files",
        "/api/",
        "/api",
        "/assets/viewer.js",
        "/splat.ply",
        "/favicon.ico",
    ] {
        assert_eq!(get(&server, t).status, 404, "{t}");
    }
    assert_eq!(get(&server, "/viewer.js?v=1").status, 200);
    // Methods: 405 with Allow.
    for m in ["POST", "PUT", "DELETE", "OPTIONS"] {
        let r = request(&server, m, "/index.html");
        assert_eq!(r.status, 405, "{m}");
        assert_eq!(r.header("Allow"), Some("GET, HEAD"));
    }
    // Malformed: HTTP/1.1 without Host, garbage, another version.
    let addr = server.addr();
    assert_eq!(exchange(addr, "GET / HTTP/1.1\r\n\r\n").status, 400);
    assert_eq!(exchange(addr, "hello\r\n\r\n").status, 400);
    assert_eq!(
        exchange(addr, "GET / HTTP/3.0\r\nHost: x\r\n\r\n").status,
        505
    );
    // A loopback server answers only to loopback names (DNS rebinding).
    let port = addr.port();
    let r = exchange(
        addr,
        &format!("GET / HTTP/1.1\r\nHost: evil.example:{port}\r\n\r\n"),
    );
    assert_eq!(r.status, 403);
    let r = exchange(
        addr,
        &format!("GET / HTTP/1.1\r\nHost: localhost:{port}\r\n\r\n"),
    );
    assert_eq!(r.status, 200);
}

#[test]
fn dotdot_gets_404() {
    let dir = tempfile::tempdir().unwrap();
    let secret = dir.path().join("secret.txt");
    std::fs::write(&secret, b"SECRET-DOTDOT").unwrap();
    let (server, _) = serve_ply(dir.path(), &small(2));
    assert_404(
        &server,
        &[
            "/../secret.txt",
            "/files/../secret.txt",
            "/files/../../../../../../etc/passwd",
            "/files/../files/splat.ply",
            "/x/../index.html",
            "/./index.html",
            "/files/./splat.ply",
            "/..",
            "/files/..\\secret.txt",
        ],
        b"SECRET-DOTDOT",
    );
}

#[test]
fn absolute_paths_get_404() {
    let dir = tempfile::tempdir().unwrap();
    let (server, ply) = serve_ply(dir.path(), &small(2));
    let abs = ply.display().to_string();
    let port = server.addr().port();
    let absolute_form = format!("http://127.0.0.1:{port}/index.html");
    let abs_root = format!("/{abs}");
    assert_404(
        &server,
        &[
            "/etc/passwd",
            "//etc/passwd",
            &abs,
            &abs_root,
            &absolute_form,
            "file:///etc/passwd",
            "C:\\Windows\\win.ini",
            "*",
        ],
        b"root:",
    );
}

#[test]
fn percent_encoded_traversal_gets_404() {
    let dir = tempfile::tempdir().unwrap();
    let secret = dir.path().join("secret.txt");
    std::fs::write(&secret, b"SECRET-PERCENT").unwrap();
    let (server, _) = serve_ply(dir.path(), &small(2));
    assert_404(
        &server,
        &[
            "/%2e%2e%2fsecret.txt",
            "/files/%2e%2e%2f%2e%2e%2fsecret.txt",
            "/%2E%2E/%2E%2E/etc/passwd",
            "/..%2fsecret.txt",
            "/files%2Fsplat.ply",
            "/files%2fsplat.ply",
            "/%2fetc%2fpasswd",
            "/%252e%252e%252fsecret.txt",
            "/files%252Fsplat.ply",
            "/index%2Ehtml",
            "/files/splat.ply%00",
            "/%c0%ae%c0%ae/secret.txt",
        ],
        b"SECRET-PERCENT",
    );
}

#[test]
fn symlinks_out_of_the_served_set_get_404() {
    let dir = tempfile::tempdir().unwrap();
    let outside = dir.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    let secret = outside.join("secret.ply");
    // A valid splat, so only the symlink rule can keep it out.
    small(7).write(&secret).unwrap();
    let secret_bytes = std::fs::read(&secret).unwrap();
    let run = dir.path().join("run");
    fake_run(&run);
    // vanilla's init cloud becomes a link out of the run; a stray link too.
    std::fs::remove_file(run.join("fuse/vanilla/init.ply")).unwrap();
    std::os::unix::fs::symlink(&secret, run.join("fuse/vanilla/init.ply")).unwrap();
    std::os::unix::fs::symlink(&secret, run.join("evil.ply")).unwrap();
    std::os::unix::fs::symlink(&outside, run.join("train/evil")).unwrap();

    let site = Site::open(&run, None).unwrap();
    let scene = site.scene().clone();
    assert_eq!(
        scene
            .init_clouds
            .iter()
            .map(|c| c.label.as_str())
            .collect::<Vec<_>>(),
        ["ours_n10"]
    );
    assert!(
        scene
            .notes
            .iter()
            .any(|n| n.contains("outside the run folder")),
        "{:?}",
        scene.notes
    );
    for (_, f) in site.files() {
        assert!(f
            .canonical
            .starts_with(std::fs::canonicalize(&run).unwrap()));
    }
    let server = Server::start(site, &loopback_any_port()).unwrap();
    let probe = &secret_bytes[secret_bytes.len() - 64..];
    assert_404(
        &server,
        &[
            "/files/init-1.ply",
            "/evil.ply",
            "/files/evil.ply",
            "/train/evil/secret.ply",
            "/files/train/evil/secret.ply",
        ],
        probe,
    );
    assert_eq!(get(&server, "/files/init-0.ply").status, 200);
    drop(server);

    // A trained model that links out of the run is refused at start-up.
    let model = run.join("train/ours_n10/point_cloud/iteration_30/point_cloud.ply");
    std::fs::remove_file(&model).unwrap();
    std::os::unix::fs::symlink(&secret, &model).unwrap();
    let err = Site::open(&run, None).unwrap_err().to_string();
    assert!(
        err.contains(&model.display().to_string()) && err.contains("outside the run"),
        "{err}"
    );

    // A served file swapped for a link elsewhere after start-up: 404.
    let plain = dir.path().join("plain");
    std::fs::create_dir_all(&plain).unwrap();
    let (server, ply) = serve_ply(&plain, &small(2));
    assert_eq!(get(&server, "/files/splat.ply").status, 200);
    std::fs::remove_file(&ply).unwrap();
    std::os::unix::fs::symlink(&secret, &ply).unwrap();
    assert_404(&server, &["/files/splat.ply"], probe);
}

// ------------------------------------------------------------------ bad input

#[test]
fn bad_input_is_a_clear_error_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-run");
    let err = Site::open(&missing, None).unwrap_err().to_string();
    assert!(err.contains(&missing.display().to_string()), "{err}");

    // A file that is there but is not a 3DGS splat is not a start-up
    // error: see a_file_that_is_not_3dgs_is_named_on_the_page.

    // A run with no train stage, and one whose train stage has no model.
    let run = dir.path().join("run");
    std::fs::create_dir_all(run.join("fuse")).unwrap();
    let err = Site::open(&run, None).unwrap_err().to_string();
    assert!(
        err.contains(&run.display().to_string()) && err.contains("no trained model"),
        "{err}"
    );
    std::fs::create_dir_all(run.join("train/vanilla")).unwrap();
    let err = Site::open(&run, None).unwrap_err().to_string();
    assert!(
        err.contains("train") && err.contains("no trained model"),
        "{err}"
    );
    std::fs::create_dir_all(run.join("train/vanilla/point_cloud")).unwrap();
    let err = Site::open(&run, None).unwrap_err().to_string();
    assert!(
        err.contains("point_cloud") && err.contains("iteration_"),
        "{err}"
    );

    // The command line: non-zero exit, the path in the message, no panic.
    for (path, what) in [(&missing, "cannot open"), (&run, "iteration_")] {
        let out = Command::new(env!("CARGO_BIN_EXE_omnisplat"))
            .args(["view", "--port", "0"])
            .arg(path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{}: {stderr}", path.display());
        assert!(
            stderr.contains("error:") && stderr.contains(what),
            "{stderr}"
        );
        assert!(stderr.contains(&path.display().to_string()), "{stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

/// Files that can be read but are not a 3DGS splat, each with (a piece of)
/// the problem the page must name.
fn not_splats(dir: &Path) -> Vec<(PathBuf, &'static str)> {
    let mut cases = Vec::new();
    let mut add = |name: &str, bytes: &[u8], problem: &'static str| {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        cases.push((path, problem));
    };
    add("plain-xyz.ply", PLAIN_XYZ.as_bytes(), "PLY format ascii");
    add("xyz-rgb.ply", &xyz_rgb_ply(), "no property f_dc_0");
    add("notes.txt", b"hello\nnot a splat\n", "no end_header");
    add(
        "<b>odd & \"named\"<i>.ply",
        b"ply\n<script>alert(1)</script>\nend_header\n",
        "header line 2 is not PLY",
    );
    let zero = dir.join("zero.ply");
    small(0).write(&zero).unwrap();
    cases.push((zero, "no Gaussians"));
    let truncated = dir.join("truncated.ply");
    small(3).write(&truncated).unwrap();
    let mut bytes = std::fs::read(&truncated).unwrap();
    bytes.truncate(bytes.len() - 7);
    std::fs::write(&truncated, &bytes).unwrap();
    cases.push((truncated, "3 vertices of"));
    cases
}

#[test]
fn a_file_that_is_not_3dgs_is_named_on_the_page() {
    let dir = tempfile::tempdir().unwrap();
    for (path, problem) in not_splats(dir.path()) {
        let name = path.display().to_string();
        let site = Site::open(&path, None).unwrap_or_else(|e| panic!("{name}: {e}"));
        let scene = site.scene();
        assert!(scene.splat.is_none(), "{name}");
        let error = scene
            .error
            .clone()
            .unwrap_or_else(|| panic!("{name}: no error"));
        assert!(
            error.contains(&name) && error.contains("not a 3DGS splat") && error.contains(problem),
            "{name}: {error}"
        );
        // Nothing of the file is served: the model URL is not on the list.
        assert_eq!(site.files().count(), 0, "{name}");
        let server = Server::start(site, &loopback_any_port()).unwrap();
        assert_404(&server, &["/files/splat.ply"], &[]);
        let json: serde_json::Value =
            serde_json::from_slice(&get(&server, "/api/scene.json").body).unwrap();
        assert!(json["splat"].is_null(), "{name}: {json}");
        assert_eq!(json["error"].as_str(), Some(error.as_str()));
        // The page itself carries the message, HTML-escaped, in its
        // (unhidden) model-error box: a file name or a header line with
        // markup in it stays text.
        for url in ["/", "/index.html"] {
            let r = get(&server, url);
            assert_eq!(r.status, 200);
            assert_eq!(r.header("Content-Type"), Some("text/html; charset=utf-8"));
            let page = String::from_utf8(r.body).unwrap();
            assert!(
                page.contains(r#"<div id="model-error" role="alert">"#),
                "{page}"
            );
            assert!(!page.contains(r#"<div id="model-error" hidden>"#));
            assert!(page.contains("is not a 3DGS splat: "), "{page}");
            assert!(page.contains(problem), "{name}: {page}");
            assert!(
                !page.contains("<b>") && !page.contains("<script>alert"),
                "{page}"
            );
        }
    }
    // The markup in the name and in the quoted header line, escaped.
    let odd = dir.path().join("<b>odd & \"named\"<i>.ply");
    let server = Server::start(Site::open(&odd, None).unwrap(), &loopback_any_port()).unwrap();
    let page = String::from_utf8(get(&server, "/").body).unwrap();
    assert!(
        page.contains("&lt;b&gt;odd &amp; &quot;named&quot;&lt;i&gt;.ply is not a 3DGS splat"),
        "{page}"
    );
    assert!(
        page.contains("&#39;&lt;script&gt;alert(1)&lt;/script&gt;&#39;"),
        "{page}"
    );
    drop(server);

    // The command line serves it, and the log names the file and the
    // problem.
    let plain = dir.path().join("plain-xyz.ply");
    let mut child = Command::new(env!("CARGO_BIN_EXE_omnisplat"))
        .args(["view", "--port", "0"])
        .arg(&plain)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let line = stdout
        .lines()
        .next()
        .map(|l| l.unwrap())
        .unwrap_or_default();
    let _ = child.kill();
    let _ = child.wait();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert!(line.contains("http://127.0.0.1:"), "{line} / {stderr}");
    assert!(
        stderr.contains("WARN")
            && stderr.contains(&plain.display().to_string())
            && stderr.contains("not a 3DGS splat: PLY format ascii"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn a_run_whose_model_is_not_3dgs_says_so_and_keeps_its_layers() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    fake_run(&run);
    let model = run.join("train/ours_n10/point_cloud/iteration_30/point_cloud.ply");
    std::fs::write(&model, xyz_rgb_ply()).unwrap();
    let site = Site::open(&run, None).unwrap();
    let s = site.scene();
    assert!(s.splat.is_none());
    let error = s.error.as_deref().unwrap();
    assert!(
        error.contains(&model.display().to_string()) && error.contains("no property f_dc_0"),
        "{error}"
    );
    // The other layers are there, framed by the init clouds (x 0..5 at
    // y 0, z 1) since the model has no Gaussians to frame.
    assert_eq!(s.init_clouds.len(), 2);
    assert_eq!(s.cameras.len(), 2);
    assert_eq!(s.trajectory.as_ref().unwrap().points.len(), 3);
    assert!(s.notes.is_empty(), "{:?}", s.notes);
    assert!((s.bounds.center[0] - 2.5).abs() < 1.0, "{:?}", s.bounds);
    assert!(s.bounds.radius > 1.0 && s.frustum_depth > 0.0);
    let urls: Vec<_> = site.files().map(|(u, _)| u.to_string()).collect();
    assert_eq!(urls, ["/files/init-0.ply", "/files/init-1.ply"]);
    let server = Server::start(site, &loopback_any_port()).unwrap();
    assert_404(&server, &["/files/splat.ply"], &[]);
    assert_eq!(get(&server, "/files/init-0.ply").status, 200);
    let page = String::from_utf8(get(&server, "/").body).unwrap();
    assert!(
        page.contains(&format!("{} is not a 3DGS splat", model.display())),
        "{page}"
    );
    drop(server);

    // An init cloud that is not 3DGS: a note, not served; the rest stays.
    fake_run(&run);
    std::fs::write(run.join("fuse/vanilla/init.ply"), PLAIN_XYZ).unwrap();
    let site = Site::open(&run, None).unwrap();
    let s = site.scene();
    assert!(s.splat.is_some() && s.error.is_none());
    assert_eq!(s.init_clouds.len(), 1);
    assert_eq!(s.init_clouds[0].label, "ours_n10");
    assert!(
        s.notes
            .iter()
            .any(|n| n.contains("init cloud vanilla not shown") && n.contains("PLY format ascii")),
        "{:?}",
        s.notes
    );
    let urls: Vec<_> = site.files().map(|(u, _)| u.to_string()).collect();
    assert_eq!(urls, ["/files/init-0.ply", "/files/splat.ply"]);
}

#[test]
fn port_in_use_is_an_error_or_the_next_free_one() {
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("s.ply");
    small(2).write(&ply).unwrap();
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let site = Site::open(&ply, None).unwrap();
    let exact = ServeOptions {
        port: Port::Exact(port),
        ..ServeOptions::default()
    };
    let err = Server::start(site.clone(), &exact)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains(&port.to_string()) && err.contains("already in use"),
        "{err}"
    );
    let next = ServeOptions {
        port: Port::FirstFreeFrom(port),
        ..ServeOptions::default()
    };
    let server = Server::start(site, &next).unwrap();
    assert_ne!(server.addr().port(), port);
    assert!(server.addr().port() > port && server.addr().port() <= port + 20);
    assert_eq!(get(&server, "/").status, 200);
}

// ------------------------------------------------------------------ run folder

#[test]
fn run_folder_layers_are_derived_in_the_model_frame() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    fake_run(&run);
    let site = Site::open(&run, None).unwrap();
    let s = site.scene();
    // ours_n10 is preferred, at its last iteration (4 Gaussians).
    assert_eq!(s.splat.as_ref().unwrap().count, 4);
    assert!(s.error.is_none());
    assert!(
        s.title.contains("ours_n10") && s.title.contains("iteration_30"),
        "{}",
        s.title
    );
    let init: Vec<_> = s
        .init_clouds
        .iter()
        .map(|c| (c.label.as_str(), c.count))
        .collect();
    assert_eq!(init, [("ours_n10", 6), ("vanilla", 5)]);
    assert_eq!(s.cameras.len(), 2);
    for (c, want) in s.cameras.iter().zip(CENTRES) {
        assert!((DVec3::from_array(c.position) - DVec3::from_array(want)).length() < 1e-9);
        assert_eq!((c.fx, c.width, c.height), (40.0, 64, 48));
    }
    assert_eq!(s.cameras[0].name, "frame_00_F.png");
    let t = s.trajectory.as_ref().unwrap();
    assert_eq!(t.points.len(), 3);
    for (p, want) in t.points.iter().zip(LIDAR_SFM) {
        assert!(
            (DVec3::from_array(*p) - DVec3::from_array(want)).length() < 1e-6,
            "{p:?}"
        );
    }
    assert!((DVec3::from_array(s.up) - DVec3::NEG_Y).length() < 1e-6);
    assert!(s.notes.is_empty(), "{:?}", s.notes);
    assert!(s.frustum_depth > 0.0);
    // The served files are exactly the model and the two init clouds.
    let urls: Vec<_> = site.files().map(|(u, _)| u.to_string()).collect();
    assert_eq!(
        urls,
        ["/files/init-0.ply", "/files/init-1.ply", "/files/splat.ply"]
    );
    let server = Server::start(site, &loopback_any_port()).unwrap();
    let scene: serde_json::Value =
        serde_json::from_slice(&get(&server, "/api/scene.json").body).unwrap();
    assert_eq!(scene["cameras"].as_array().unwrap().len(), 2);
    for (url, _) in server.site().files() {
        assert_eq!(get(&server, url).status, 200, "{url}");
    }
    drop(server);

    // --variant vanilla: its model, its init cloud only.
    let v = Site::open(&run, Some("vanilla")).unwrap();
    assert_eq!(v.scene().splat.as_ref().unwrap().count, 2);
    assert_eq!(v.scene().init_clouds.len(), 1);
    // vanilla has no sparse model in this run: a note, not an error.
    assert!(v.scene().cameras.is_empty());
    assert!(
        v.scene().notes.iter().any(|n| n.contains("camera frusta")),
        "{:?}",
        v.scene().notes
    );
    let err = Site::open(&run, Some("ours_n99")).unwrap_err().to_string();
    assert!(
        err.contains("ours_n99") && err.contains("ours_n10, vanilla"),
        "{err}"
    );
    // --variant on a PLY makes no sense.
    let ply = run.join("fuse/vanilla/init.ply");
    assert!(Site::open(&ply, Some("vanilla")).is_err());

    // No lidar-map stage: the trajectory is a note.
    std::fs::remove_dir_all(run.join("lidar-map")).unwrap();
    let s = Site::open(&run, None).unwrap();
    assert!(s.scene().trajectory.is_none());
    assert!(s.scene().notes.iter().any(|n| n.contains("trajectory.tum")));
    // A corrupt alignment is an error naming it.
    fake_run(&run);
    std::fs::write(run.join("align/alignment.json"), b"{").unwrap();
    let err = Site::open(&run, None).unwrap_err().to_string();
    assert!(err.contains("alignment.json"), "{err}");
}

// ------------------------------------------------------------ headless browser

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser"].iter().find_map(|name| {
        std::env::var_os("PATH").and_then(|paths| {
            std::env::split_paths(&paths)
                .map(|d| d.join(name))
                .find(|p| p.is_file())
        })
    })
}

/// Mean colour (0..255) of the `half`-pixel square around (x, y).
fn mean_rgb(img: &image::RgbImage, x: u32, y: u32, half: u32) -> [f64; 3] {
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for yy in y - half..=y + half {
        for xx in x - half..=x + half {
            let p = img.get_pixel(xx, yy).0;
            for c in 0..3 {
                sum[c] += p[c] as f64;
            }
            n += 1.0;
        }
    }
    sum.map(|s| s / n)
}

fn assert_close(what: &str, got: [f64; 3], want: [u8; 3], tol: f64) {
    let d = (0..3)
        .map(|c| (got[c] - want[c] as f64).abs())
        .fold(0.0, f64::max);
    assert!(
        d <= tol,
        "{what}: mean colour {got:?}, expected about {want:?} (max difference {d:.1} > {tol})"
    );
}

/// Chromium, or None after printing SKIPPED for `test` (a failure when
/// OMNISPLAT_REQUIRE_BROWSER=1).
fn chromium_or_skip(test: &str) -> Option<PathBuf> {
    let found = chromium();
    if found.is_none() {
        if std::env::var("OMNISPLAT_REQUIRE_BROWSER").as_deref() == Ok("1") {
            panic!("chromium is required (OMNISPLAT_REQUIRE_BROWSER=1) but is not on PATH");
        }
        eprintln!("SKIPPED: {test}: no chromium (apt-get install chromium)");
    }
    found
}

/// Run headless Chromium on `url` at `w`x`h` with `output` (--screenshot=..
/// or --dump-dom) and return what it printed on stdout; fails the test if
/// it exits non-zero or runs past a minute.
fn run_chromium(browser: &Path, dir: &Path, (w, h): (u32, u32), output: &str, url: &str) -> String {
    let started = Instant::now();
    let mut child = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--disable-background-networking",
            "--hide-scrollbars",
            "--force-device-scale-factor=1",
            &format!("--window-size={w},{h}"),
            &format!("--user-data-dir={}", dir.join("profile").display()),
            output,
            url,
        ])
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Both pipes drained on threads, so a full one cannot stall chromium.
    let drain = |pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = std::io::BufReader::new(pipe).read_to_string(&mut s);
            s
        })
    };
    let out = drain(Box::new(child.stdout.take().unwrap()));
    let log = drain(Box::new(child.stderr.take().unwrap()));
    let limit = Duration::from_secs(60);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let log = log.join().unwrap_or_default();
    let tail: String = log.lines().rev().take(30).collect::<Vec<_>>().join("\n");
    let status =
        status.unwrap_or_else(|| panic!("chromium ran past {limit:?}; its log ends:\n{tail}"));
    assert!(
        status.success(),
        "chromium failed ({status}); its log ends:\n{tail}"
    );
    eprintln!("chromium took {:.1} s", started.elapsed().as_secs_f64());
    out.join().unwrap_or_default()
}

#[test]
fn headless_chromium_renders_the_splat() {
    let Some(browser) = chromium_or_skip("headless_chromium_renders_the_splat") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (server, _) = serve_ply(dir.path(), &tiny_splat());
    let shot = dir.path().join("shot.png");
    let (w, h) = (640u32, 480u32);
    let started = Instant::now();
    // ?wait: the page holds its load event (and so the screenshot) until
    // it has reported its first frame.
    run_chromium(
        &browser,
        dir.path(),
        (w, h),
        &format!("--screenshot={}", shot.display()),
        &format!("{}?wait", server.url()),
    );

    let reports = server.reports();
    let errors: Vec<_> = reports.iter().filter(|r| r.event == "error").collect();
    assert!(errors.is_empty(), "the page logged errors: {errors:?}");
    assert!(
        reports.iter().any(|r| r.event == "first-frame"),
        "the page reported no first frame: {reports:?}"
    );

    let img = image::open(&shot).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (w, h));
    // Not blank: many pixels away from the black background, and more than
    // one colour among them.
    let lit = img.pixels().filter(|p| p.0.iter().any(|&c| c > 60)).count();
    let frac = lit as f64 / (w * h) as f64;
    assert!(
        frac > 0.02 && frac < 0.9,
        "{:.1}% of the screenshot is lit",
        100.0 * frac
    );
    // The red cluster at the centre, green above, blue below, yellow to
    // the right: the splat's colours where the model frame puts them (the
    // view of an OpenCV camera looking along +z at the splat's centre).
    let (cx, cy) = (w / 2, h / 2);
    let tol = 30.0;
    assert_close("centre", mean_rgb(&img, cx, cy, 12), RED, tol);
    // Offsets of the outer Gaussians: 1.2 / (2 r tan 30°) of half the
    // height, r the bounds radius (1.2 √2).
    let off = |half: u32| {
        (1.2 / (2.0 * 1.2 * 2f64.sqrt() * (30f64).to_radians().tan()) * half as f64) as u32
    };
    let dy = off(h / 2);
    let dx = off(h / 2); // the same scale horizontally (square pixels)
    assert_close("above", mean_rgb(&img, cx, cy - dy, 4), GREEN, tol);
    assert_close("below", mean_rgb(&img, cx, cy + dy, 4), BLUE, tol);
    assert_close("right", mean_rgb(&img, cx + dx, cy, 4), YELLOW, tol);
    assert_close("left", mean_rgb(&img, cx - dx, cy, 4), BLUE, tol);
    // Between the cluster and the outer Gaussians: background.
    let gap = mean_rgb(&img, cx + dx / 2 + 10, cy - dy / 2 - 10, 3);
    assert!(
        gap.iter().all(|&c| c < 40.0),
        "gap is {gap:?}, not background"
    );
    assert!(started.elapsed() < Duration::from_secs(60));
}

#[test]
fn headless_chromium_says_a_plain_ply_is_not_a_splat() {
    let Some(browser) = chromium_or_skip("headless_chromium_says_a_plain_ply_is_not_a_splat")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // Markup in the name: it must reach the page as text.
    let ply = dir.path().join("plain <xyz> & co.ply");
    std::fs::write(&ply, PLAIN_XYZ).unwrap();
    let server = Server::start(Site::open(&ply, None).unwrap(), &loopback_any_port()).unwrap();
    let started = Instant::now();
    // ?wait holds the load event, and so --dump-dom, until the page has
    // reported that it has no model to show.
    let dom = run_chromium(
        &browser,
        dir.path(),
        (640, 480),
        "--dump-dom",
        &format!("{}?wait", server.url()),
    );

    let reports = server.reports();
    let errors: Vec<_> = reports.iter().filter(|r| r.event == "error").collect();
    assert!(errors.is_empty(), "the page logged errors: {errors:?}");
    let said = reports
        .iter()
        .find(|r| r.event == "no-model")
        .unwrap_or_else(|| panic!("the page did not report its missing model: {reports:?}"));
    assert!(said.detail.contains("not a 3DGS splat"), "{said:?}");
    // The message is on the page, naming the file (escaped) and the
    // problem; the script saw it (the body's status) and made no canvas.
    let dir_text = dir.path().display().to_string();
    assert!(
        dom.contains(&format!(
            "{dir_text}/plain &lt;xyz&gt; &amp; co.ply is not a 3DGS splat: PLY format ascii"
        )),
        "{dom}"
    );
    assert!(dom.contains(r#"id="model-error""#), "{dom}");
    assert!(
        !dom.contains("<xyz>"),
        "raw markup from the file name: {dom}"
    );
    assert!(dom.contains(r#"data-status="no-model""#), "{dom}");
    assert!(!dom.contains("<canvas"), "{dom}");
    // Nor the orbit/fly switch, with nothing to steer.
    assert!(
        dom.contains(r#"<label style="display: none;">controls"#),
        "{dom}"
    );
    assert!(started.elapsed() < Duration::from_secs(60));
}
