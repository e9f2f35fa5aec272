//! A self loop: each destination row's own projected features, where the
//! row is present (a softmax over one edge is 1: no attention).

/// The message: V's rows where present.
#[inline(always)]
pub(super) fn forward(values: &[f32], present: &[f32]) -> Vec<f32> {
    present_rows(values, present)
}

/// dV: the aggregate's gradient where present.
#[inline(always)]
pub(super) fn backward(dagg: &[f32], present: &[f32]) -> Vec<f32> {
    present_rows(dagg, present)
}

/// Row i of x times present[i] (a self loop's message, and its gradient).
#[inline(always)]
fn present_rows(x: &[f32], present: &[f32]) -> Vec<f32> {
    let width = x.len() / present.len().max(1);
    let mut out = vec![0.0; x.len()];
    for ((o, x), &p) in out
        .chunks_exact_mut(width)
        .zip(x.chunks_exact(width))
        .zip(present)
    {
        for (o, x) in o.iter_mut().zip(x) {
            *o = x * p;
        }
    }
    out
}
