//! RGBA8 images packed one pixel per u32 (r in the low byte): the layout the
//! image kernels read and write, so uploads are a plain byte copy.

use std::path::Path;

use crate::error::{Error, Result};

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u32>,
}

impl PackedImage {
    pub fn new(width: u32, height: u32, pixels: Vec<u32>) -> Self {
        debug_assert_eq!(pixels.len(), width as usize * height as usize);
        PackedImage {
            width,
            height,
            pixels,
        }
    }

    pub fn from_fn(width: u32, height: u32, f: impl Fn(u32, u32) -> [u8; 4]) -> Self {
        let mut pixels = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                pixels.push(pack(f(x, y)));
            }
        }
        PackedImage::new(width, height, pixels)
    }

    pub fn get(&self, x: u32, y: u32) -> [u8; 4] {
        unpack(self.pixels[(y * self.width + x) as usize])
    }

    pub fn from_rgba(img: image::RgbaImage) -> Self {
        let (w, h) = img.dimensions();
        let pixels = bytemuck::cast_slice::<u8, [u8; 4]>(img.as_raw())
            .iter()
            .map(|&p| pack(p))
            .collect();
        PackedImage::new(w, h, pixels)
    }

    pub fn to_rgba(&self) -> image::RgbaImage {
        let bytes: Vec<u8> = self.pixels.iter().flat_map(|&p| unpack(p)).collect();
        image::RgbaImage::from_raw(self.width, self.height, bytes).expect("size matches")
    }

    /// Whether every pixel is opaque, so the image can be saved as RGB.
    pub fn is_opaque(&self) -> bool {
        self.pixels.iter().all(|&p| p >> 24 == 255)
    }
}

pub fn pack(p: [u8; 4]) -> u32 {
    u32::from_le_bytes(p)
}

pub fn unpack(p: u32) -> [u8; 4] {
    p.to_le_bytes()
}

/// Load any PNG/JPEG as RGBA8, with the file and the reason on failure.
pub fn load_image(path: &Path) -> Result<PackedImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let format = image::guess_format(&bytes)
        .map_err(|_| Error::bad_file(path, "not a PNG or JPEG image (unrecognised header)"))?;
    let img = image::load_from_memory_with_format(&bytes, format)
        .map_err(|e| Error::bad_file(path, format!("cannot decode {format:?} image: {e}")))?;
    Ok(PackedImage::from_rgba(img.to_rgba8()))
}

/// Save as PNG (RGB when opaque, else RGBA), atomically.
pub fn save_png(path: &Path, img: &PackedImage) -> Result<()> {
    let rgba = img.to_rgba();
    let dynamic = if img.is_opaque() {
        image::DynamicImage::ImageRgb8(image::DynamicImage::ImageRgba8(rgba).to_rgb8())
    } else {
        image::DynamicImage::ImageRgba8(rgba)
    };
    save_dynamic_png(path, &dynamic)
}

/// Save any image (a 16-bit grey depth map, say) as PNG, atomically.
pub fn save_dynamic_png(path: &Path, dynamic: &image::DynamicImage) -> Result<()> {
    let mut encoded = Vec::new();
    dynamic
        .write_to(
            &mut std::io::Cursor::new(&mut encoded),
            image::ImageFormat::Png,
        )
        .map_err(|e| Error::bad_file(path, format!("cannot encode PNG: {e}")))?;
    super::atomic::write_atomic(path, &encoded)
}

/// Peak signal-to-noise ratio over RGB (alpha ignored), in dB.
pub fn psnr_rgb(a: &PackedImage, b: &PackedImage) -> f64 {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let mut se = 0.0f64;
    for (&p, &q) in a.pixels.iter().zip(&b.pixels) {
        let (p, q) = (unpack(p), unpack(q));
        for c in 0..3 {
            let d = p[c] as f64 - q[c] as f64;
            se += d * d;
        }
    }
    let mse = se / (a.pixels.len() as f64 * 3.0);
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}
