//! What every CPU kernel shares: a Flex tensor's values as a slice, changed in place where no
//! other tensor holds them, a Flex tensor from values, and the pointer parallel tasks write
//! disjoint outputs through. The kernels import this module and [`super::gemm`], never each
//! other both ways.

use burn::backend::TensorMetadata;
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Shape, TensorData};

/// A Flex tensor's values, contiguous (a copy only when they are not).
pub(crate) fn f32s(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(
            t.to_contiguous()
                .into_data()
                .try_into_vec::<f32>()
                .expect("the CPU kernels are only called on f32 tensors"),
        ),
    }
}

/// `t`'s values changed by `apply`: in its own buffer when no other tensor holds it (a copy of
/// a large gradient costs tens of ms), else in a copy.
pub(crate) fn in_place(mut t: FlexTensor, apply: impl FnOnce(&mut [f32])) -> FlexTensor {
    if let (Some((start, end)), DType::F32) = (t.layout().contiguous_offsets(), t.dtype())
        && let Some(storage) = t.try_storage_mut::<f32>()
    {
        apply(&mut storage[start..end]);
        return t;
    }
    let mut v = f32s(&t).into_owned();
    apply(&mut v);
    FlexTensor::from_data(TensorData::new(v, t.shape()))
}

/// Whether [`in_place`] would change `t` in its own buffer (no other tensor holds it).
pub(crate) fn owns_buffer(t: &mut FlexTensor) -> bool {
    t.layout().contiguous_offsets().is_some()
        && t.dtype() == DType::F32
        && t.try_storage_mut::<f32>().is_some()
}

/// A Flex tensor of `values` in `shape`.
pub(crate) fn tensor(values: Vec<f32>, shape: impl Into<Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// A pointer that parallel tasks write disjoint elements through.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(pub(crate) *mut f32);
// SAFETY: only used where every task writes its own elements (see the users).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}
