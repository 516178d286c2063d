//! Host <-> device convenience calls for tests and small one-off reads. A
//! stage chains kernels in a [`super::Batch`] and reads back once instead.

use super::context::GpuContext;
use super::memory::TrackedBuffer;
use crate::error::Result;

impl GpuContext {
    /// A (pooled) storage buffer holding `words`.
    pub fn upload_words(&self, label: &str, words: &[u32]) -> Result<TrackedBuffer> {
        let buf = self.storage_buffer(label, (words.len() as u64) * 4)?;
        self.write_words(&buf, 0, words);
        Ok(buf)
    }

    /// A (pooled) storage buffer holding `bytes`, zero-padded to whole words.
    pub fn upload_bytes(&self, label: &str, bytes: &[u8]) -> Result<TrackedBuffer> {
        let buf = self.storage_buffer(label, bytes.len() as u64)?;
        let whole = bytes.len() / 4 * 4;
        self.write_bytes(&buf, 0, &bytes[..whole]);
        if whole < bytes.len() {
            let mut tail = [0u8; 4];
            tail[..bytes.len() - whole].copy_from_slice(&bytes[whole..]);
            self.write_bytes(&buf, whole as u64, &tail);
        }
        Ok(buf)
    }

    /// Copy `count` words starting at word `first` of `buffer` back to the
    /// host: one submission and one wait (per 64 MiB).
    pub fn read_words(&self, buffer: &wgpu::Buffer, first: u64, count: u64) -> Result<Vec<u32>> {
        if count == 0 {
            return Ok(Vec::new());
        }
        let mut batch = self.batch("readback");
        let slot = batch.read_words(buffer, first, count);
        Ok(batch.finish()?.words(slot))
    }

    /// The whole (requested) buffer as words.
    pub fn read_all_words(&self, buffer: &TrackedBuffer) -> Result<Vec<u32>> {
        self.read_words(buffer, 0, buffer.size() / 4)
    }

    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }
}
