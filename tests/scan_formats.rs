//! LiDAR scan files: round trips of every format and PCD encoding,
//! hand-written fixtures in the shapes real drivers and tools produce, LZF,
//! and bad input (truncation, lying headers, NaN points, missing files).

use std::path::{Path, PathBuf};

mod common;

use omnisplat::io::pointcloud::lzf;
use omnisplat::io::pointcloud::{
    read_scan, write_scan, LoadedScan, PcdEncoding, PointCloud, ScanFormat,
};
use omnisplat::Error;

const PCD_ENCODINGS: [PcdEncoding; 3] = [
    PcdEncoding::Ascii,
    PcdEncoding::Binary,
    PcdEncoding::BinaryCompressed,
];

/// Deterministic xorshift, enough for test data.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A cloud with every attribute, awkward values included: -0.0, a
/// subnormal, large coordinates, fractional intensity, a u32::MAX offset.
fn sample_cloud(n: usize) -> PointCloud {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut points: Vec<[f32; 3]> = (0..n)
        .map(|_| [0, 1, 2].map(|_| (rng.unit() - 0.5) * 200.0))
        .collect();
    points[0] = [-0.0, 1e-40, 123_456.79];
    points[1] = [-98_765.43, 0.0, -1.0];
    let intensity = (0..n).map(|_| (rng.next() % 4096) as f32 * 0.25).collect();
    let mut time: Vec<i64> = (0..n as i64)
        .map(|i| i * 97_000 + (rng.next() % 1000) as i64)
        .collect();
    time[0] = 0;
    time[n - 1] = u32::MAX as i64;
    let rgb = (0..n)
        .map(|_| {
            let v = rng.next().to_le_bytes();
            [v[0], v[1], v[2]]
        })
        .collect();
    PointCloud {
        points,
        intensity: Some(intensity),
        time_offset_ns: Some(time),
        rgb: Some(rgb),
    }
}

fn file_name(path: &Path) -> String {
    path.file_name().unwrap().to_string_lossy().into_owned()
}

/// Reading `path` fails, and the message names the file.
fn expect_err(path: &Path) -> String {
    match read_scan(path) {
        Ok(scan) => panic!(
            "{} read as {} points, expected an error",
            path.display(),
            scan.cloud.len()
        ),
        Err(e) => {
            let msg = e.to_string();
            assert!(
                msg.contains(&file_name(path)),
                "error does not name the file: {msg}"
            );
            msg
        }
    }
}

fn read_ok(path: &Path) -> LoadedScan {
    read_scan(path).unwrap_or_else(|e| panic!("{e}"))
}

fn write_bytes(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

// ---------------------------------------------------------------- round trips

#[test]
fn pcd_round_trips_exactly_in_every_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let full = sample_cloud(3000);
    let bare = PointCloud {
        points: full.points.clone(),
        ..PointCloud::default()
    };
    for encoding in PCD_ENCODINGS {
        for (label, cloud) in [
            ("full", &full),
            ("bare", &bare),
            ("empty", &PointCloud::default()),
        ] {
            let path = dir.path().join(format!("{label}_{encoding:?}.pcd"));
            write_scan(&path, cloud, ScanFormat::Pcd(encoding)).unwrap();
            let scan = read_ok(&path);
            assert_eq!(scan.dropped_non_finite, 0);
            assert_eq!(&scan.cloud, cloud, "{label} {encoding:?}");
            // Bit-exact, including the sign of -0.0 and the subnormal.
            let bits = |c: &PointCloud| {
                c.points
                    .iter()
                    .flatten()
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&scan.cloud), bits(cloud));
        }
    }
    // Compression is real on LiDAR-like data: rings of constant elevation,
    // a few intensity levels, one colour.
    let rings = PointCloud {
        points: (0..4000)
            .map(|i| [(i % 1000) as f32 * 0.01, 1.0, (i / 1000) as f32])
            .collect(),
        intensity: Some((0..4000).map(|i| (i % 8) as f32).collect()),
        time_offset_ns: None,
        rgb: Some(vec![[10, 200, 30]; 4000]),
    };
    let size = |encoding: PcdEncoding| {
        let path = dir.path().join("rings.pcd");
        write_scan(&path, &rings, ScanFormat::Pcd(encoding)).unwrap();
        assert_eq!(read_ok(&path).cloud, rings);
        std::fs::metadata(&path).unwrap().len()
    };
    let (packed, plain) = (
        size(PcdEncoding::BinaryCompressed),
        size(PcdEncoding::Binary),
    );
    assert!(packed * 2 < plain, "compressed {packed} vs binary {plain}");
}

#[test]
fn ply_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let full = sample_cloud(2000);
    let partial = PointCloud {
        rgb: None,
        time_offset_ns: None,
        ..full.clone()
    };
    for (label, cloud) in [
        ("full", &full),
        ("partial", &partial),
        ("empty", &PointCloud::default()),
    ] {
        let path = dir.path().join(format!("{label}.ply"));
        write_scan(&path, cloud, ScanFormat::Ply).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
        assert_eq!(&read_ok(&path).cloud, cloud, "{label}");
    }
}

#[test]
fn kitti_round_trips_points_and_reflectance() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(500);
    let path = dir.path().join("000042.bin");
    write_scan(&path, &cloud, ScanFormat::KittiBin).unwrap();
    assert_eq!(std::fs::metadata(&path).unwrap().len(), 500 * 16);
    let scan = read_ok(&path);
    assert_eq!(scan.cloud.points, cloud.points);
    assert_eq!(scan.cloud.intensity, cloud.intensity);
    assert!(scan.cloud.time_offset_ns.is_none() && scan.cloud.rgb.is_none());

    // No intensity is written as reflectance 0.
    let bare = PointCloud {
        points: cloud.points.clone(),
        ..PointCloud::default()
    };
    write_scan(&path, &bare, ScanFormat::KittiBin).unwrap();
    assert_eq!(read_ok(&path).cloud.intensity, Some(vec![0.0; 500]));
}

#[test]
fn las_round_trips_within_its_scale() {
    let dir = tempfile::tempdir().unwrap();
    let full = sample_cloud(1500);
    let no_rgb = PointCloud {
        rgb: None,
        ..full.clone()
    };
    let no_time = PointCloud {
        time_offset_ns: None,
        ..full.clone()
    };
    for (label, cloud, format) in [
        ("full", &full, 3u8),
        ("no_rgb", &no_rgb, 1),
        ("no_time", &no_time, 2),
    ] {
        let path = dir.path().join(format!("{label}.las"));
        write_scan(&path, cloud, ScanFormat::Las).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..4], b"LASF");
        assert_eq!(
            (bytes[24], bytes[25], bytes[104]),
            (1, 2, format),
            "{label}"
        );
        let scan = read_ok(&path);
        assert_eq!(scan.cloud.len(), cloud.len());
        for (got, want) in scan.cloud.points.iter().zip(&cloud.points) {
            for axis in 0..3 {
                // Half the 0.1 mm step, plus f32 rounding of large coordinates.
                let tol = 0.5e-4 + want[axis].abs() * 1.2e-7;
                assert!(
                    (got[axis] - want[axis]).abs() <= tol,
                    "{label}: {got:?} vs {want:?}"
                );
            }
        }
        let rounded: Vec<f32> = cloud
            .intensity
            .as_ref()
            .unwrap()
            .iter()
            .map(|v| v.round())
            .collect();
        assert_eq!(scan.cloud.intensity, Some(rounded), "{label}");
        // The first offset is 0, so offsets from the first point are the originals.
        assert_eq!(scan.cloud.time_offset_ns, cloud.time_offset_ns, "{label}");
        assert_eq!(scan.cloud.rgb, cloud.rgb, "{label}");
    }
    let empty = dir.path().join("empty.las");
    write_scan(&empty, &PointCloud::default(), ScanFormat::Las).unwrap();
    assert_eq!(read_ok(&empty).cloud.len(), 0);
}

#[test]
fn las_reads_gps_time_relative_to_the_first_point() {
    let dir = tempfile::tempdir().unwrap();
    let mut cloud = sample_cloud(10);
    let shifted: Vec<i64> = cloud
        .time_offset_ns
        .as_ref()
        .unwrap()
        .iter()
        .map(|t| t + 5_000)
        .collect();
    cloud.time_offset_ns = Some(shifted);
    let path = dir.path().join("shifted.las");
    write_scan(&path, &cloud, ScanFormat::Las).unwrap();
    let times = read_ok(&path).cloud.time_offset_ns.unwrap();
    let want: Vec<i64> = cloud
        .time_offset_ns
        .unwrap()
        .iter()
        .map(|t| t - 5_000)
        .collect();
    assert_eq!(times, want);
}

// ---------------------------------------------------------------- fixtures

#[test]
fn ascii_pcd_with_unknown_and_multi_count_fields() {
    let dir = tempfile::tempdir().unwrap();
    // `normal` has COUNT 3, `ring` and `_` are unknown and must be skipped by
    // COUNT; intensity is U1; `t` is Ouster-style u32 nanoseconds; rgb is
    // PCL's packed float, written as the integer of its bits (as PCL does)
    // in one line and as a float in the other.
    let rgb_float = f32::from_bits(0x0012_3456);
    let pcd = String::from(
        "# .PCD v0.7 - Point Cloud Data file format\n\
         VERSION 0.7\n\
         FIELDS x normal y z ring intensity _ t rgb\n\
         SIZE 4 4 4 8 2 1 1 4 4\n\
         TYPE F F F F U U U U F\n\
         COUNT 1 3 1 1 1 1 2 1 1\n\
         WIDTH 2\n\
         HEIGHT 1\n\
         VIEWPOINT 0 0 0 1 0 0 0\n\
         POINTS 2\n\
         DATA ascii\n\
         1.5 0.1 0.2 0.3 -2.25 3e2 7 200 0 0 1000 16711680\n\
         \n\
         nan 9 9 9 1 1 0 10 0 0 0 0\n",
    );
    let path = write_bytes(dir.path(), "fixture.pcd", pcd.as_bytes());
    // The second point is NaN: dropped and counted.
    let scan = read_ok(&path);
    assert_eq!(scan.dropped_non_finite, 1);
    assert_eq!(scan.cloud.points, vec![[1.5, -2.25, 300.0]]);
    assert_eq!(scan.cloud.intensity, Some(vec![200.0]));
    assert_eq!(scan.cloud.time_offset_ns, Some(vec![1000]));
    assert_eq!(scan.cloud.rgb, Some(vec![[255, 0, 0]]));

    let pcd = pcd.replace("16711680\n\nnan", &format!("{rgb_float:e}\n\n3"));
    let path = write_bytes(dir.path(), "fixture2.pcd", pcd.as_bytes());
    let scan = read_ok(&path);
    assert_eq!(scan.dropped_non_finite, 0);
    assert_eq!(scan.cloud.rgb, Some(vec![[0x12, 0x34, 0x56], [0, 0, 0]]));
    assert_eq!(scan.cloud.points[1], [3.0, 1.0, 1.0]);
}

#[test]
fn binary_pcd_with_velodyne_float_seconds_time() {
    let dir = tempfile::tempdir().unwrap();
    // Velodyne ROS driver layout: x y z intensity ring time, time in F4 seconds.
    let mut pcd = b"VERSION 0.7\nFIELDS x y z intensity ring time\nSIZE 4 4 4 4 2 4\nTYPE F F F F U F\nCOUNT 1 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA binary\n".to_vec();
    let times = [0.0f32, 0.05, -0.0125];
    for (i, t) in times.iter().enumerate() {
        for v in [i as f32, 2.0 * i as f32, -1.0, 17.0 + i as f32] {
            pcd.extend_from_slice(&v.to_le_bytes());
        }
        pcd.extend_from_slice(&(i as u16 + 5).to_le_bytes());
        pcd.extend_from_slice(&t.to_le_bytes());
    }
    let path = write_bytes(dir.path(), "velodyne.pcd", &pcd);
    let scan = read_ok(&path);
    assert_eq!(
        scan.cloud.points,
        vec![[0.0, 0.0, -1.0], [1.0, 2.0, -1.0], [2.0, 4.0, -1.0]]
    );
    assert_eq!(scan.cloud.intensity, Some(vec![17.0, 18.0, 19.0]));
    let want: Vec<i64> = times
        .iter()
        .map(|&t| (f64::from(t) * 1e9).round() as i64)
        .collect();
    assert_eq!(scan.cloud.time_offset_ns, Some(want.clone()));
    // ... which is the intended 0, 50 ms, -12.5 ms to within f32's precision.
    for (got, intended) in want.iter().zip([0i64, 50_000_000, -12_500_000]) {
        assert!((got - intended).abs() < 10, "{got} vs {intended}");
    }
}

/// LZF literal runs only: a valid stream built without our compressor.
fn literal_lzf(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for run in data.chunks(32) {
        out.push(run.len() as u8 - 1);
        out.extend_from_slice(run);
    }
    out
}

#[test]
fn binary_compressed_pcd_is_field_major_with_mixed_sizes() {
    let dir = tempfile::tempdir().unwrap();
    // F8 coordinates, an unknown 2-count U2 field, a U4 rgb and Hesai-style
    // absolute F8 `timestamp`; the SoA block is built by hand.
    let xs = [1.0f64, 2.0, 3.0];
    let ys = [-1.0f64, -2.0, -3.0];
    let zs = [0.5f64, 0.25, 0.125];
    let stamps = [1_700_000_000.25f64, 1_700_000_000.5, 1_700_000_000.0];
    let mut soa = Vec::new();
    for v in xs {
        soa.extend_from_slice(&v.to_le_bytes());
    }
    for i in 0..3u16 {
        soa.extend_from_slice(&i.to_le_bytes());
        soa.extend_from_slice(&(i * 10).to_le_bytes());
    }
    for v in ys {
        soa.extend_from_slice(&v.to_le_bytes());
    }
    for v in zs {
        soa.extend_from_slice(&v.to_le_bytes());
    }
    for c in [0x00ff_0000u32, 0x0000_ff00, 0xff00_00ff] {
        soa.extend_from_slice(&c.to_le_bytes());
    }
    for v in stamps {
        soa.extend_from_slice(&v.to_le_bytes());
    }
    let header = b"VERSION 0.7\nFIELDS x extra y z rgb timestamp\nSIZE 8 2 8 8 4 8\nTYPE F U F F U F\nCOUNT 1 2 1 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary_compressed\n";
    for (label, stream) in [
        ("literal", literal_lzf(&soa)),
        ("packed", lzf::compress(&soa)),
    ] {
        let mut pcd = header.to_vec();
        pcd.extend_from_slice(&(stream.len() as u32).to_le_bytes());
        pcd.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        pcd.extend_from_slice(&stream);
        let path = write_bytes(dir.path(), &format!("{label}.pcd"), &pcd);
        let scan = read_ok(&path);
        assert_eq!(
            scan.cloud.points,
            vec![[1.0, -1.0, 0.5], [2.0, -2.0, 0.25], [3.0, -3.0, 0.125]]
        );
        assert_eq!(
            scan.cloud.rgb,
            Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]])
        );
        // Absolute timestamps become offsets from the first point.
        assert_eq!(
            scan.cloud.time_offset_ns,
            Some(vec![0, 250_000_000, -250_000_000])
        );
        assert!(scan.cloud.intensity.is_none());
    }
}

const ASCII_PLY_WITH_FACES: &str = "ply\r
format ascii 1.0\r
comment made by hand\r
element vertex 4\r
property float x\r
property float y\r
property float z\r
property uchar red\r
property uchar green\r
property uchar blue\r
property double time\r
element face 2\r
property list uchar int vertex_indices\r
property uchar flags\r
end_header\r
0 0 0 255 0 0 0.0\r
1 0 0 0 255 0 0.001\r
0 1 0 0 0 255 0.002\r
0 0 1.5 10 20 30 0.1\r
3 0 1 2 7\r
4 0 1 2 3 12\r
";

#[test]
fn ply_with_a_face_element_after_the_vertices() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_bytes(dir.path(), "mesh.ply", ASCII_PLY_WITH_FACES.as_bytes());
    let scan = read_ok(&path);
    assert_eq!(
        scan.cloud.points,
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.5]
        ]
    );
    assert_eq!(
        scan.cloud.rgb,
        Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]])
    );
    assert_eq!(
        scan.cloud.time_offset_ns,
        Some(vec![0, 1_000_000, 2_000_000, 100_000_000])
    );
    assert!(scan.cloud.intensity.is_none());

    // The same in binary, faces first: they must be stepped over by their list counts.
    let mut ply = b"ply\nformat binary_little_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uint t\nend_header\n".to_vec();
    for face in [&[0i32, 1, 2][..], &[1, 0, 1, 0, 1]] {
        ply.push(face.len() as u8);
        for i in face {
            ply.extend_from_slice(&i.to_le_bytes());
        }
    }
    for (p, t) in [([1.0f32, 2.0, 3.0], 0u32), ([4.0, 5.0, 6.0], 99_999)] {
        for v in p {
            ply.extend_from_slice(&v.to_le_bytes());
        }
        ply.extend_from_slice(&t.to_le_bytes());
    }
    let path = write_bytes(dir.path(), "faces_first.ply", &ply);
    let scan = read_ok(&path);
    assert_eq!(scan.cloud.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(scan.cloud.time_offset_ns, Some(vec![0, 99_999]));
}

#[test]
fn ply_with_cloudcompare_scalar_intensity() {
    let dir = tempfile::tempdir().unwrap();
    // CloudCompare's export header, as in real sensor files.
    let mut ply = b"ply\nformat binary_little_endian 1.0\ncomment Created by CloudCompare v2.11.1 (Anoia)\nobj_info Generated by CloudCompare!\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty float scalar_intensity\nend_header\n".to_vec();
    let points = [
        [1.0f32, 2.0, 3.0],
        [f32::INFINITY, 0.0, 0.0],
        [-4.0, 5.5, 6.25],
    ];
    for (i, p) in points.iter().enumerate() {
        for v in p {
            ply.extend_from_slice(&v.to_le_bytes());
        }
        ply.extend_from_slice(&(i as f32 * 10.0 + 0.5).to_le_bytes());
    }
    let path = write_bytes(dir.path(), "cloudcompare.ply", &ply);
    let scan = read_ok(&path);
    assert_eq!(scan.dropped_non_finite, 1);
    assert_eq!(scan.cloud.points, vec![[1.0, 2.0, 3.0], [-4.0, 5.5, 6.25]]);
    assert_eq!(scan.cloud.intensity, Some(vec![0.5, 20.5]));
}

/// A LAS 1.4 header (375 bytes) for `format`, with `n` points of `record_len`.
fn las14_header(format: u8, record_len: u16, n: u64, scale: f64, offset: [f64; 3]) -> Vec<u8> {
    let mut h = vec![0u8; 375];
    h[..4].copy_from_slice(b"LASF");
    h[24] = 1;
    h[25] = 4;
    h[94..96].copy_from_slice(&375u16.to_le_bytes());
    h[96..100].copy_from_slice(&375u32.to_le_bytes());
    h[104] = format;
    h[105..107].copy_from_slice(&record_len.to_le_bytes());
    for axis in 0..3 {
        h[131 + 8 * axis..139 + 8 * axis].copy_from_slice(&scale.to_le_bytes());
        h[155 + 8 * axis..163 + 8 * axis].copy_from_slice(&offset[axis].to_le_bytes());
    }
    // Formats 6+ leave the legacy count 0 and use the 64-bit one.
    h[247..255].copy_from_slice(&n.to_le_bytes());
    h
}

#[test]
fn las_1_4_point_format_7_with_extra_bytes() {
    let dir = tempfile::tempdir().unwrap();
    // Format 7 is 36 bytes; these records carry 4 extra bytes, to be skipped.
    let mut las = las14_header(7, 40, 2, 0.001, [500_000.0, 4_000_000.0, 10.0]);
    for (i, (xyz, gps)) in [
        ([1000i32, -2000, 3], 300_000_000.125f64),
        ([0, 0, -10_000], 300_000_000.0),
    ]
    .into_iter()
    .enumerate()
    {
        for v in xyz {
            las.extend_from_slice(&v.to_le_bytes());
        }
        las.extend_from_slice(&(40_000u16 + i as u16).to_le_bytes());
        las.extend_from_slice(&[0x11, 0, 2, 0]); // returns, flags, class, user data
        las.extend_from_slice(&0i16.to_le_bytes()); // scan angle
        las.extend_from_slice(&0u16.to_le_bytes()); // source id
        las.extend_from_slice(&gps.to_le_bytes());
        for c in [0xff00u16, 0x1234, 0x00ff] {
            las.extend_from_slice(&c.to_le_bytes());
        }
        las.extend_from_slice(&[0xee; 4]);
    }
    let path = write_bytes(dir.path(), "survey.las", &las);
    let scan = read_ok(&path);
    assert_eq!(
        scan.cloud.points,
        vec![
            [500_001.0, 3_999_998.0, 10.003],
            [500_000.0, 4_000_000.0, 0.0]
        ]
    );
    assert_eq!(scan.cloud.intensity, Some(vec![40_000.0, 40_001.0]));
    assert_eq!(scan.cloud.time_offset_ns, Some(vec![0, -125_000_000]));
    assert_eq!(scan.cloud.rgb, Some(vec![[0xff, 0x12, 0x00]; 2]));

    // Format 6 has no colour; LAZ and waveform formats are refused by name.
    let mut las6 = las14_header(6, 30, 1, 0.01, [0.0; 3]);
    las6.extend_from_slice(&[0u8; 30]);
    let path6 = write_bytes(dir.path(), "f6.las", &las6);
    let scan = read_ok(&path6);
    assert_eq!(scan.cloud.points, vec![[0.0; 3]]);
    assert!(scan.cloud.rgb.is_none() && scan.cloud.time_offset_ns.is_some());
    for (format, word) in [(0x87u8, "LAZ"), (4, "format 4")] {
        las6[104] = format;
        let path = write_bytes(dir.path(), "refused.las", &las6);
        let msg = expect_err(&path);
        assert!(msg.contains(word), "{msg}");
    }
}

// ---------------------------------------------------------------- LZF

#[test]
fn lzf_round_trips_random_repetitive_and_empty_data() {
    let mut rng = Rng(42);
    let random: Vec<u8> = (0..100_000).map(|_| rng.next() as u8).collect();
    let repetitive: Vec<u8> = (0..100_000u32).map(|i| (i % 7) as u8 * 3).collect();
    let floats: Vec<u8> = (0..20_000)
        .flat_map(|i| (i as f32 * 0.01).to_le_bytes())
        .collect();
    for (label, data) in [
        ("random", random),
        ("repetitive", repetitive),
        ("floats", floats),
        ("empty", Vec::new()),
        ("one", vec![9]),
        ("two", vec![9, 9]),
    ] {
        let packed = lzf::compress(&data);
        assert_eq!(
            lzf::decompress(&packed, data.len()).unwrap(),
            data,
            "{label}"
        );
        match label {
            // Incompressible data grows by at most one control byte per 32.
            "random" => assert!(packed.len() <= data.len() + data.len() / 32 + 1),
            "repetitive" => assert!(packed.len() < data.len() / 50, "{}", packed.len()),
            _ => {}
        }
    }
}

#[test]
fn corrupted_lzf_streams_are_errors_not_panics() {
    let data: Vec<u8> = (0..5000u32).map(|i| (i / 3 % 17) as u8).collect();
    let packed = lzf::compress(&data);
    // Every cut of the stream is short (or overruns), never a panic.
    for cut in 0..packed.len() {
        assert!(
            lzf::decompress(&packed[..cut], data.len()).is_err(),
            "cut {cut}"
        );
    }
    // Every single-byte corruption returns (Ok with other bytes, or Err).
    let mut bad = packed.clone();
    for i in 0..packed.len() {
        for flip in [0x01u8, 0x80, 0xff] {
            bad[i] ^= flip;
            if let Ok(out) = lzf::decompress(&bad, data.len()) {
                assert_eq!(out.len(), data.len());
            }
            bad[i] ^= flip;
        }
    }
    // A reference before the start of the output is reported as such.
    let err = lzf::decompress(&[0, b'a', 0x20, 0x05], 4).unwrap_err();
    assert!(err.to_string().contains("before the start"), "{err}");
}

// ---------------------------------------------------------------- bad input

#[test]
fn truncated_files_of_every_format_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud(40);
    let formats = [
        ("pcd_binary.pcd", ScanFormat::Pcd(PcdEncoding::Binary)),
        (
            "pcd_compressed.pcd",
            ScanFormat::Pcd(PcdEncoding::BinaryCompressed),
        ),
        ("pcd_ascii.pcd", ScanFormat::Pcd(PcdEncoding::Ascii)),
        ("cloud.ply", ScanFormat::Ply),
        ("scan.bin", ScanFormat::KittiBin),
        ("survey.las", ScanFormat::Las),
    ];
    for (name, format) in formats {
        let full = dir.path().join(name);
        write_scan(&full, &cloud, format).unwrap();
        let bytes = std::fs::read(&full).unwrap();
        let cut_name = format!("cut_{name}");
        let cuts: Vec<usize> = match format {
            // Text can only be seen to be short once a whole line is missing:
            // a cut inside the last number still leaves a valid number.
            ScanFormat::Pcd(PcdEncoding::Ascii) => {
                let last_line = bytes[..bytes.len() - 1]
                    .iter()
                    .rposition(|&b| b == b'\n')
                    .unwrap()
                    + 1;
                (0..last_line).collect()
            }
            // A whole number of records is a valid, shorter KITTI scan.
            ScanFormat::KittiBin => (0..bytes.len()).filter(|n| n % 16 != 0).collect(),
            _ => (0..bytes.len()).collect(),
        };
        assert!(cuts.len() > 100, "{name}");
        for cut in cuts {
            let path = write_bytes(dir.path(), &cut_name, &bytes[..cut]);
            let msg = expect_err(&path);
            assert!(!msg.is_empty(), "{name} cut at {cut}");
        }
    }
    // And the hand-written ascii PLY, cut anywhere before its last line.
    let text = ASCII_PLY_WITH_FACES.as_bytes();
    let last_line = text[..text.len() - 1]
        .iter()
        .rposition(|&b| b == b'\n')
        .unwrap()
        + 1;
    for cut in 0..last_line {
        expect_err(&write_bytes(dir.path(), "cut_ascii.ply", &text[..cut]));
    }
}

#[test]
fn lying_headers_are_errors_that_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let pcd_head = |fields: &str, sizes: &str, types: &str, w: &str, points: &str, data: &str| {
        format!("VERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nWIDTH {w}\nHEIGHT 1\nPOINTS {points}\nDATA {data}\n")
    };
    let xyz =
        |w: &str, points: &str, data: &str| pcd_head("x y z", "4 4 4", "F F F", w, points, data);
    let mut two_points = Vec::new();
    for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0] {
        two_points.extend_from_slice(&v.to_le_bytes());
    }
    let with_data = |head: String, data: &[u8]| [head.as_bytes(), data].concat();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("more_points.pcd", with_data(xyz("3", "3", "binary"), &two_points), "truncated"),
        ("more_points_ascii.pcd", with_data(xyz("3", "3", "ascii"), b"1 2 3\n4 5 6\n"), "only 2"),
        ("grid.pcd", with_data(xyz("3", "2", "binary"), &two_points), "WIDTH × HEIGHT"),
        ("absurd.pcd", with_data(xyz("999999999999999999", "999999999999999999", "binary"), &two_points), "points"),
        ("half_float.pcd", with_data(pcd_head("x y z", "4 4 2", "F F F", "2", "2", "binary"), &two_points), "TYPE F with SIZE 2"),
        ("u3.pcd", with_data(pcd_head("x y z i", "4 4 4 3", "F F F U", "1", "1", "binary"), &[0; 15]), "SIZE 3"),
        ("int_xyz.pcd", with_data(pcd_head("x y z", "4 4 4", "I I I", "2", "2", "binary"), &two_points), "F4 or F8"),
        ("no_z.pcd", with_data(pcd_head("x y w", "4 4 4", "F F F", "2", "2", "binary"), &two_points), "'z'"),
        ("mismatch.pcd", with_data(pcd_head("x y z", "4 4", "F F F", "2", "2", "binary"), &two_points), "SIZE lists 2"),
        ("encoding.pcd", with_data(xyz("2", "2", "zip"), &two_points), "DATA 'zip'"),
        ("ascii_word.pcd", with_data(xyz("1", "1", "ascii"), b"1 two 3\n"), "not a number"),
        ("ascii_short_line.pcd", with_data(xyz("1", "1", "ascii"), b"1 2\n"), "has 2 values"),
        (
            "ply_no_x.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\nproperty float z\nend_header\n1 2\n".to_vec(),
            "'x'",
        ),
        (
            "ply_no_vertex.ply",
            b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n".to_vec(),
            "no vertex",
        ),
        (
            "ply_count.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n".iter().chain(&two_points).copied().collect(),
            "after 2 of its 5",
        ),
        (
            "ply_type.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float16 x\nend_header\n".to_vec(),
            "float16",
        ),
        (
            "ply_list.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int v\nend_header\n1 2 3\n-1\n".to_vec(),
            "length of a list",
        ),
        ("not_ply.ply", b"PLY\n".to_vec(), "does not start with 'ply'"),
        ("odd.bin", vec![0; 33], "multiple of 16"),
        ("las_count.las", las14_header(6, 30, 3, 0.01, [0.0; 3]).into_iter().chain([0; 60]).collect(), "promises 3 points"),
        ("las_record.las", las14_header(7, 30, 0, 0.01, [0.0; 3]), "at least 36"),
        ("las_scale.las", las14_header(6, 30, 0, 0.0, [0.0; 3]), "scale"),
        ("las_magic.las", vec![b'x'; 400], "LASF"),
    ];
    for (name, bytes, expected) in cases {
        let path = write_bytes(dir.path(), name, &bytes);
        let msg = expect_err(&path);
        assert!(msg.contains(expected), "{name}: '{msg}' lacks '{expected}'");
    }

    // binary_compressed whose sizes disagree with the header or the file.
    let stream = lzf::compress(&two_points);
    let compressed = |packed: u32, unpacked: u32, stream: &[u8]| {
        let mut v = xyz("2", "2", "binary_compressed").into_bytes();
        v.extend_from_slice(&packed.to_le_bytes());
        v.extend_from_slice(&unpacked.to_le_bytes());
        v.extend_from_slice(stream);
        v
    };
    let n = stream.len() as u32;
    // An LZF stream that writes past the announced size: a long run of 'a's.
    let overrun = [0u8, b'a', 0xe0, 40, 0x00];
    for (name, bytes, expected) in [
        (
            "lzf_unpacked.pcd",
            compressed(n, 20, &stream),
            "unpacks to 20",
        ),
        (
            "lzf_packed.pcd",
            compressed(n + 10, 24, &stream),
            "truncated",
        ),
        (
            "lzf_overrun.pcd",
            compressed(overrun.len() as u32, 24, &overrun),
            "more than the expected 24",
        ),
        (
            "lzf_garbage.pcd",
            compressed(3, 24, &[0xff, 0xff, 0xff]),
            "corrupt",
        ),
        (
            "lzf_no_sizes.pcd",
            xyz("2", "2", "binary_compressed").into_bytes(),
            "size words",
        ),
    ] {
        let path = write_bytes(dir.path(), name, &bytes);
        let msg = expect_err(&path);
        assert!(msg.contains(expected), "{name}: '{msg}' lacks '{expected}'");
    }
}

#[test]
fn non_finite_points_are_dropped_and_counted_in_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let mut cloud = sample_cloud(20);
    cloud.points[3] = [f32::NAN, 0.0, 0.0];
    cloud.points[7] = [0.0, f32::INFINITY, 0.0];
    cloud.points[8] = [0.0, 0.0, f32::NEG_INFINITY];
    let kept: Vec<usize> = (0..20).filter(|i| ![3, 7, 8].contains(i)).collect();
    let pick = |v: &Option<Vec<f32>>| {
        kept.iter()
            .map(|&i| v.as_ref().unwrap()[i])
            .collect::<Vec<_>>()
    };
    for (name, format) in [
        ("nan_ascii.pcd", ScanFormat::Pcd(PcdEncoding::Ascii)),
        ("nan_binary.pcd", ScanFormat::Pcd(PcdEncoding::Binary)),
        (
            "nan_packed.pcd",
            ScanFormat::Pcd(PcdEncoding::BinaryCompressed),
        ),
        ("nan.ply", ScanFormat::Ply),
        ("nan.bin", ScanFormat::KittiBin),
    ] {
        let path = dir.path().join(name);
        write_scan(&path, &cloud, format).unwrap();
        let scan = read_ok(&path);
        assert_eq!(scan.dropped_non_finite, 3, "{name}");
        let want: Vec<[f32; 3]> = kept.iter().map(|&i| cloud.points[i]).collect();
        assert_eq!(scan.cloud.points, want, "{name}");
        // Attributes stay aligned with the points that were kept.
        assert_eq!(scan.cloud.intensity, Some(pick(&cloud.intensity)), "{name}");
        if let Some(t) = &scan.cloud.time_offset_ns {
            let want: Vec<i64> = kept
                .iter()
                .map(|&i| cloud.time_offset_ns.as_ref().unwrap()[i])
                .collect();
            assert_eq!(t, &want, "{name}");
        }
    }
    // LAS cannot hold NaN: writing one is an error, and nothing is left behind.
    let path = dir.path().join("nan.las");
    let err = write_scan(&path, &cloud, ScanFormat::Las).unwrap_err();
    assert!(
        matches!(err, Error::InvalidArgument(_)) && err.to_string().contains("nan.las"),
        "{err}"
    );
    assert!(!path.exists());
}

#[test]
fn missing_files_and_unknown_extensions_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["absent.pcd", "absent.ply", "absent.bin", "absent.las"] {
        let path = dir.path().join(name);
        let err = read_scan(&path).unwrap_err();
        assert!(matches!(err, Error::Io { .. }), "{err}");
        assert!(err.to_string().contains(name), "{err}");
    }
    for name in ["cloud.xyz", "no_extension"] {
        let path = write_bytes(dir.path(), name, b"1 2 3\n");
        let err = read_scan(&path).unwrap_err();
        assert!(matches!(err, Error::BadFile { .. }), "{err}");
        assert!(
            err.to_string().contains(name) && err.to_string().contains("extension"),
            "{err}"
        );
    }
    // Extensions are matched in any case.
    let path = dir.path().join("UPPER.PCD");
    write_scan(
        &path,
        &sample_cloud(5),
        ScanFormat::Pcd(PcdEncoding::Binary),
    )
    .unwrap();
    assert_eq!(read_ok(&path).cloud.len(), 5);
}

#[test]
fn clouds_a_format_cannot_hold_are_refused_before_writing() {
    let dir = tempfile::tempdir().unwrap();
    let mut cloud = sample_cloud(10);
    for bad in [-1i64, u32::MAX as i64 + 1] {
        cloud.time_offset_ns.as_mut().unwrap()[4] = bad;
        for (name, format) in [
            ("t.pcd", ScanFormat::Pcd(PcdEncoding::Binary)),
            ("t.ply", ScanFormat::Ply),
        ] {
            let path = dir.path().join(name);
            let err = write_scan(&path, &cloud, format).unwrap_err().to_string();
            assert!(
                err.contains(name) && err.contains(&bad.to_string()),
                "{err}"
            );
            assert!(!path.exists());
        }
    }
    // LAS holds any offset as GPS seconds.
    let path = dir.path().join("t.las");
    write_scan(&path, &cloud, ScanFormat::Las).unwrap();
    assert_eq!(read_ok(&path).cloud.time_offset_ns, cloud.time_offset_ns);

    let mut ragged = sample_cloud(10);
    ragged.rgb.as_mut().unwrap().pop();
    let err = write_scan(&dir.path().join("r.ply"), &ragged, ScanFormat::Ply).unwrap_err();
    assert!(err.to_string().contains("9 rgb"), "{err}");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "only t.las exists"
    );
}

#[test]
fn real_lidar_source_ply_reads_all_points() {
    let Some(path) = common::shared_data_or_skip(
        "real_lidar_source_ply_reads_all_points",
        "real-lidar-pair/source.ply",
    ) else {
        return;
    };
    let scan = read_ok(&path);
    assert_eq!(scan.cloud.len() + scan.dropped_non_finite, 69_792);
    assert_eq!(scan.cloud.len(), 69_792);
    let intensity = scan
        .cloud
        .intensity
        .as_ref()
        .expect("scalar_intensity is read");
    assert!(
        intensity.iter().any(|&v| v != intensity[0]),
        "intensity varies"
    );
    // A real scan has metres-scale extent.
    let extent = (0..3)
        .map(|a| {
            let (lo, hi) = scan
                .cloud
                .points
                .iter()
                .fold((f32::MAX, f32::MIN), |(lo, hi), p| {
                    (lo.min(p[a]), hi.max(p[a]))
                });
            hi - lo
        })
        .fold(0.0f32, f32::max);
    assert!(extent > 1.0 && extent < 10_000.0, "extent {extent}");
}
