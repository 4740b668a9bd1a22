//! Reading f32 CPU tensors in place, for the custom ops' kernels (their forward gets
//! storages; their backward gets tensors, read here without copying them out).

use candle_core::{CpuStorage, Layout, Storage, StorageRef, Tensor};

/// The values of a contiguous f32 storage under `layout`; `op` names the caller in errors.
pub(crate) fn f32_slice<'a>(op: &str, s: &'a CpuStorage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<f32>()?[a..b]),
        None => candle_core::bail!("{op} expects contiguous f32 tensors"),
    }
}

/// The contiguous f32 values of a storage an in-place op writes.
pub(crate) fn f32_slice_mut<'a>(
    op: &str,
    dst: &'a mut CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'a mut [f32]> {
    let Some((a, b)) = layout.contiguous_offsets() else { candle_core::bail!("{op} expects a contiguous destination") };
    match dst {
        CpuStorage::F32(d) => Ok(&mut d[a..b]),
        _ => candle_core::bail!("{op} expects f32 tensors"),
    }
}

/// A contiguous f32 CPU tensor's values, borrowed for as long as this lives.
pub(crate) struct F32s<'a> {
    storage: StorageRef<'a>,
    range: (usize, usize),
}

impl<'a> F32s<'a> {
    pub fn of(op: &str, t: &'a Tensor) -> candle_core::Result<Self> {
        let (storage, layout) = t.storage_and_layout();
        let Some(range) = layout.contiguous_offsets() else { candle_core::bail!("{op} expects contiguous tensors") };
        Ok(Self { storage, range })
    }

    pub fn slice(&self) -> candle_core::Result<&[f32]> {
        match &*self.storage {
            Storage::Cpu(s) => Ok(&s.as_slice::<f32>()?[self.range.0..self.range.1]),
            _ => candle_core::bail!("modar's custom ops run on the CPU"),
        }
    }
}
