//! `omnisplat cubemap`: ERP image(s) -> six PINHOLE faces each, plus
//! `cameras.json` (intrinsics and face rotations) and `stage.json`.
//!
//! Every input is opened and checked (decodable header, 2:1, face size within
//! the device's limits) before the first face is written, and the output
//! folder is probed for writability first, so bad input fails fast and never
//! leaves a partial result. Each face file is written atomically.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::artifacts::{StageRecord, StageWriter};
use crate::error::{Error, Result};
use crate::geometry::cubemap::{Face, FaceCamera};
use crate::gpu::Compute;
use crate::stages::{run_stage, Context, Reuse, Stage};

use crate::io::image::{load_image, save_png};
use crate::kernels::erp_cubemap::{self, default_face_size, Filter};
use crate::kernels::erp_cubemap_cpu;

#[derive(Debug, Clone, Serialize)]
pub struct CubemapParams {
    pub input: PathBuf,
    /// None: a quarter of each panorama's width.
    pub face_size: Option<u32>,
    pub filter: Filter,
}

/// One converted panorama, as listed in `cameras.json`.
#[derive(Debug, Clone, Serialize)]
pub struct FrameFaces {
    pub frame: String,
    pub source: PathBuf,
    pub erp_width: u32,
    pub erp_height: u32,
    pub faces: Vec<FaceCamera>,
}

#[derive(Debug, Clone, Serialize)]
struct CamerasFile<'a> {
    convention: &'static str,
    frames: &'a [FrameFaces],
}

const CONVENTION: &str = "Faces are COLMAP PINHOLE cameras (x right, y down, z forward; pixel centres at +0.5) \
whose outer pixel edges span 90 degrees. q_pano_face (w x y z) maps face-camera coordinates into the \
panorama frame (x right, y down, z forward); q_face_pano is its inverse, the cam_from_world rotation \
when the panorama frame is the world.";

/// The image files of a folder (PNG/JPEG by extension), sorted by name; or
/// the file itself. Absolute, as `cameras.json` records them as sources.
pub fn list_inputs(input: &Path) -> Result<Vec<PathBuf>> {
    let meta = std::fs::metadata(input).map_err(|e| Error::io(input, e))?;
    let input = &std::fs::canonicalize(input).map_err(|e| Error::io(input, e))?;
    if meta.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(input).map_err(|e| Error::io(input, e))? {
        let path = entry.map_err(|e| Error::io(input, e))?.path();
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        if path.is_file() && matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
            files.push(path);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::bad_file(input, "folder holds no PNG or JPEG images"));
    }
    Ok(files)
}

fn frame_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "frame".into())
}

/// Check every input's header and shape before any work starts.
fn preflight(
    compute: &Compute,
    files: &[PathBuf],
    face_size: Option<u32>,
) -> Result<Vec<(u32, u32, u32)>> {
    files
        .iter()
        .map(|path| {
            let (w, h) = image::ImageReader::open(path)
                .map_err(|e| Error::io(path, e))?
                .with_guessed_format()
                .map_err(|e| Error::io(path, e))?
                .into_dimensions()
                .map_err(|e| {
                    Error::bad_file(path, format!("not a readable PNG or JPEG image: {e}"))
                })?;
            let size = face_size.unwrap_or_else(|| default_face_size(w));
            let check = match compute {
                Compute::Gpu(ctx) => erp_cubemap::validate_for_device(ctx, w, h, size),
                Compute::Cpu => erp_cubemap::validate_shape(w, h, size),
            };
            check.map_err(|e| Error::bad_file(path, e.to_string()))?;
            Ok((w, h, size))
        })
        .collect()
}

/// Which panoramas the stage converts.
#[derive(Debug, Clone)]
pub enum CubemapSource {
    /// The keyframes of the run (`keyframes` over the frames of `ingest`).
    Keyframes,
    /// Image files given by path (`omnisplat cubemap --input`), digested as inputs.
    Files(Vec<PathBuf>),
}

#[derive(Debug, Clone)]
pub struct CubemapStage {
    pub face_size: Option<u32>,
    pub filter: Filter,
    pub source: CubemapSource,
}

impl CubemapStage {
    /// The run's keyframes.
    pub fn keyframes(face_size: Option<u32>, filter: Filter) -> CubemapStage {
        CubemapStage {
            face_size,
            filter,
            source: CubemapSource::Keyframes,
        }
    }

    /// The panoramas of `params.input` (a file or a folder, listed now).
    pub fn images(params: &CubemapParams) -> Result<CubemapStage> {
        Ok(CubemapStage {
            face_size: params.face_size,
            filter: params.filter,
            source: CubemapSource::Files(list_inputs(&params.input)?),
        })
    }
}

impl Stage for CubemapStage {
    fn name(&self) -> &'static str {
        "cubemap"
    }

    fn parameters(&self) -> serde_json::Value {
        serde_json::json!({ "face_size": self.face_size, "filter": self.filter })
    }

    fn upstream(&self) -> Vec<&'static str> {
        match self.source {
            CubemapSource::Keyframes => vec!["ingest", "keyframes"],
            CubemapSource::Files(_) => Vec::new(),
        }
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(match &self.source {
            // The frames are the log's, digested by ingest.
            CubemapSource::Keyframes => Vec::new(),
            CubemapSource::Files(files) => files.clone(),
        })
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let files = match &self.source {
            CubemapSource::Keyframes => {
                let ingested = ctx.ingested()?;
                let keyframes = crate::stages::keyframes::load(&ctx.stage_dir("keyframes"))?;
                ingested
                    .log
                    .frames
                    .iter()
                    .filter(|f| keyframes.contains(&f.index))
                    .map(|f| f.path.clone())
                    .collect()
            }
            CubemapSource::Files(files) => files.clone(),
        };
        convert(ctx.compute, &files, self.face_size, self.filter, writer)?;
        Ok(())
    }
}

/// Convert every panorama under `params.input` into the stage folder `out`
/// (always run, not reused; its previous content is replaced when the stage
/// commits).
pub fn run(compute: &Compute, params: &CubemapParams, out: &Path) -> Result<StageRecord> {
    let stage = CubemapStage::images(params)?;
    Ok(run_stage(&Context::beside(compute, out), &stage, out, Reuse::Never)?.record)
}

/// The stage body: faces, `cameras.json` and `faces.csv` into `writer`.
pub fn convert(
    compute: &Compute,
    files: &[PathBuf],
    face_size: Option<u32>,
    filter: Filter,
    writer: &mut StageWriter,
) -> Result<Vec<FrameFaces>> {
    let shapes = preflight(compute, files, face_size)?;
    let bar = crate::progress::bar(files.len() as u64, "cubemap");
    let mut frames = Vec::with_capacity(files.len());
    let mut rows = Vec::new();
    // The CPU sampling map, built for the first panorama and reused while the
    // shape stays the same (it is freed with the stage, not kept in a cache).
    let mut cpu_map = None;
    for (path, &(w, h, size)) in files.iter().zip(&shapes) {
        let erp = load_image(path)?;
        if (erp.width, erp.height) != (w, h) {
            return Err(Error::bad_file(path, "image size changed while reading"));
        }
        let faces = match compute {
            Compute::Cpu => erp_cubemap_cpu::erp_to_cubemap_cpu(&mut cpu_map, &erp, size, filter),
            Compute::Gpu(_) => erp_cubemap::erp_to_cubemap(compute, &erp, size, filter),
        }
        .map_err(|e| Error::bad_file(path, e.to_string()))?;
        let name = frame_name(path);
        let mut cameras = Vec::with_capacity(6);
        for (face, img) in Face::ALL.iter().zip(&faces) {
            let file = format!("{name}_{}.png", face.letter());
            save_png(&writer.dir().join(&file), img)?;
            writer.record_output(&file);
            rows.push(vec![
                name.clone(),
                face.letter().to_string(),
                file.clone(),
                size.to_string(),
            ]);
            cameras.push(FaceCamera::new(*face, size, file));
        }
        tracing::debug!(frame = %name, size, "wrote six faces");
        frames.push(FrameFaces {
            frame: name,
            source: path.clone(),
            erp_width: w,
            erp_height: h,
            faces: cameras,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();

    let json = serde_json::to_vec_pretty(&CamerasFile {
        convention: CONVENTION,
        frames: &frames,
    })
    .expect("cameras serialise");
    writer.write("cameras.json", &json)?;
    writer.write_csv("faces.csv", &["frame", "face", "file", "size"], rows)?;
    writer.count("frames", frames.len());
    writer.count("faces", frames.len() * 6);
    let megapixels: f64 = frames
        .iter()
        .map(|f| 6.0 * f.faces[0].width as f64 * f.faces[0].height as f64 / 1e6)
        .sum();
    writer.count("output_megapixels", (megapixels * 1000.0).round() / 1000.0);
    tracing::info!(frames = frames.len(), "cubemap done");
    Ok(frames)
}
