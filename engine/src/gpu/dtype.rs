//! The element types buffers have on the device (shared by the context,
//! the pipeline cache and the launches).

/// A weight or activation element type on the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DeviceDType {
    /// 32-bit float.
    F32,
    /// 16-bit float (needs `SHADER_F16`; arithmetic stays F32).
    F16,
}

impl DeviceDType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DeviceDType::F32 => 4,
            DeviceDType::F16 => 2,
        }
    }
}
