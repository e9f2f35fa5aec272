//! HetGCN's aggregation: the mean of a destination's sources' values (zero
//! where it has none).

use super::{Lists, incoming};

/// agg_i = the mean of V_j over i's sources, [rows, width].
#[inline(always)]
pub(super) fn forward(lists: Lists, values: &[f32]) -> Vec<f32> {
    let Lists {
        offsets,
        src,
        rows,
        width,
        ..
    } = lists;
    let mut agg = vec![0.0; rows * width];
    for i in 0..rows {
        let (lo, hi) = incoming(offsets, i);
        if lo == hi {
            continue;
        }
        let w = 1.0 / (hi - lo) as f32;
        let dst = &mut agg[i * width..][..width];
        for e in lo..hi {
            axpy(dst, w, &values[src[e] as usize * width..][..width]);
        }
    }
    agg
}

/// dV, [rs, width]: each destination's gradient shared evenly among its sources.
#[inline(always)]
pub(super) fn backward(lists: Lists, dagg: &[f32]) -> Vec<f32> {
    let Lists {
        offsets,
        src,
        rows,
        rs,
        width,
    } = lists;
    let mut dv = vec![0.0; rs * width];
    for i in 0..rows {
        let (lo, hi) = incoming(offsets, i);
        if lo == hi {
            continue;
        }
        let w = 1.0 / (hi - lo) as f32;
        for &j in &src[lo..hi] {
            let j = j as usize;
            axpy(
                &mut dv[j * width..][..width],
                w,
                &dagg[i * width..][..width],
            );
        }
    }
    dv
}

/// y += w x
#[inline(always)]
fn axpy(y: &mut [f32], w: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += w * x;
    }
}
