//! Compute pipelines with explicit bind group layouts.
//!
//! Layouts are declared by the host rather than derived ("auto" layout drops
//! bindings an entry point does not touch, which turns a harmless unused
//! binding into a bind-group mismatch). The conformance suite checks the
//! declared layout against naga's reflection of the shader, so the two cannot
//! drift apart silently.

use super::context::GpuContext;
use crate::error::{Error, Result};

/// The kind of one binding of group 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Binding {
    Uniform,
    StorageRead,
    StorageReadWrite,
}

pub struct Kernel {
    pub shader: &'static str,
    pub entry: &'static str,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    bindings: Vec<(u32, Binding)>,
}

impl Kernel {
    pub(crate) fn new(
        ctx: &GpuContext,
        shader: &'static str,
        source: &'static str,
        entry: &'static str,
        bindings: &[(u32, Binding)],
    ) -> Result<Kernel> {
        let device = &ctx.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(shader),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let entries: Vec<wgpu::BindGroupLayoutEntry> = bindings
            .iter()
            .map(|&(i, b)| wgpu::BindGroupLayoutEntry {
                binding: i,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match b {
                        Binding::Uniform => wgpu::BufferBindingType::Uniform,
                        Binding::StorageRead => {
                            wgpu::BufferBindingType::Storage { read_only: true }
                        }
                        Binding::StorageReadWrite => {
                            wgpu::BufferBindingType::Storage { read_only: false }
                        }
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(entry),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(entry),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(entry),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu {
                context: format!("compiling {shader}.wgsl entry point '{entry}'"),
                message: e.to_string(),
            });
        }
        Ok(Kernel {
            shader,
            entry,
            pipeline,
            layout,
            bindings: bindings.to_vec(),
        })
    }

    /// The declared bindings, in order: (binding index, kind).
    pub fn bindings(&self) -> &[(u32, Binding)] {
        &self.bindings
    }

    /// How many storage resources a dispatch of this kernel takes.
    pub fn storage_bindings(&self) -> usize {
        self.bindings
            .iter()
            .filter(|(_, b)| *b != Binding::Uniform)
            .count()
    }

    pub(crate) fn layout(&self) -> &wgpu::BindGroupLayout {
        &self.layout
    }

    pub(crate) fn pipeline(&self) -> &wgpu::ComputePipeline {
        &self.pipeline
    }
}
