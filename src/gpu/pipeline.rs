//! Compute pipelines whose bind group layouts come from the shader itself.
//!
//! The WGSL states each kernel's interface once: [`reflect_bindings`] reads,
//! with naga, which group-0 bindings an entry point uses and how each is
//! declared (uniform, read-only or read-write storage), and the layout is
//! built from that. The host never restates a binding list; a dispatch
//! passes its storage buffers in ascending binding order
//! ([`super::Batch::dispatch`] checks the count).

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
    ) -> Result<Kernel> {
        let bindings = reflect_bindings(shader, source, entry)?;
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
            bindings,
        })
    }

    /// The bindings the entry point uses, ascending: (binding index, kind).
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

/// One binding an entry point uses, as its declaration states it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reflected {
    pub binding: u32,
    pub name: String,
    pub kind: Binding,
}

/// The group-0 bindings `entry` of `source` uses, ascending by binding
/// index, each with the kind its declaration gives (a read_write buffer the
/// entry only reads is still read_write: the layout must match the
/// declaration).
pub fn reflect_bindings(shader: &str, source: &str, entry: &str) -> Result<Vec<(u32, Binding)>> {
    Ok(reflect(shader, source, entry)?
        .into_iter()
        .map(|r| (r.binding, r.kind))
        .collect())
}

/// [`reflect_bindings`] with the variables' names.
pub fn reflect(shader: &str, source: &str, entry: &str) -> Result<Vec<Reflected>> {
    let bad = |message: String| Error::Gpu {
        context: format!("reflecting shaders/{shader}.wgsl entry point '{entry}'"),
        message,
    };
    let module = naga::front::wgsl::parse_str(source).map_err(|e| bad(e.emit_to_string(source)))?;
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .map_err(|e| bad(e.emit_to_string(source)))?;
    let index = module
        .entry_points
        .iter()
        .position(|e| e.name == entry)
        .ok_or_else(|| bad("no such entry point".into()))?;
    let uses = info.get_entry_point(index);
    let mut bindings = Vec::new();
    for (handle, var) in module.global_variables.iter() {
        let Some(binding) = &var.binding else {
            continue;
        };
        if uses[handle].is_empty() {
            continue;
        }
        let name = var.name.clone().unwrap_or_default();
        if binding.group != 0 {
            return Err(bad(format!("'{name}' is outside group 0")));
        }
        let kind = match var.space {
            naga::AddressSpace::Uniform => Binding::Uniform,
            naga::AddressSpace::Storage { access }
                if access.contains(naga::StorageAccess::STORE) =>
            {
                Binding::StorageReadWrite
            }
            naga::AddressSpace::Storage { .. } => Binding::StorageRead,
            other => return Err(bad(format!("'{name}' is in address space {other:?}"))),
        };
        bindings.push(Reflected {
            binding: binding.binding,
            name,
            kind,
        });
    }
    bindings.sort_by_key(|b| b.binding);
    Ok(bindings)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Only the bindings the entry uses, ascending, with their declared
    /// access; a missing entry point is an error.
    #[test]
    fn bindings_come_from_the_shader() {
        let source = "
            @group(0) @binding(0) var<uniform> p: vec4<u32>;
            @group(0) @binding(3) var<storage, read> a: array<u32>;
            @group(0) @binding(1) var<storage, read_write> b: array<u32>;
            @group(0) @binding(2) var<storage, read_write> unused: array<u32>;
            @compute @workgroup_size(64)
            fn main(@builtin(global_invocation_id) g: vec3<u32>) { b[g.x] = a[g.x] + p.x; }
            @compute @workgroup_size(64)
            fn only_reads(@builtin(global_invocation_id) g: vec3<u32>) { let x = b[g.x]; }
        ";
        assert_eq!(
            reflect_bindings("t", source, "main").unwrap(),
            vec![
                (0, Binding::Uniform),
                (1, Binding::StorageReadWrite),
                (3, Binding::StorageRead)
            ]
        );
        // Declared read_write, only read: the layout follows the declaration.
        assert_eq!(
            reflect_bindings("t", source, "only_reads").unwrap(),
            vec![(1, Binding::StorageReadWrite)]
        );
        assert!(reflect_bindings("t", source, "missing").is_err());
    }
}
