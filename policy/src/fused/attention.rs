//! The attention relation (HetGAT): per-head logits from the sources' and
//! the destination's scores, a softmax over each destination's incoming
//! edges, and the weighted sum of the sources' values; and its backward.

use super::gemm::product;
use super::heads::{Heads, MAX_HEADS};
use super::{Grads, Lists, Saved, SavedRelation, Spec, View, add, incoming, leaky, leaky_slope};

/// What the backward pass reads of the forward pass, beside the values.
/// Rows of the layer's width are interleaved ([`Heads`]).
#[derive(Default)]
pub(super) struct SavedAttention {
    /// a_src interleaved, [width].
    a_src: Vec<f32>,
    /// Per edge and head: attention weight and the logit before its LeakyReLU.
    alpha: Vec<f32>,
    pre: Vec<f32>,
    /// The destination projection folded with a_dst, [F_d, heads].
    fold_dst: Vec<f32>,
}

/// The aggregate [rows, width] of V = h_s W_phi (`values`, [rs, width]) over
/// the edge lists, weighted by attention; (a_src, a_dst) are input slots.
#[inline(always)]
pub(super) fn forward<const L: usize>(
    hw: Heads<L>,
    views: &[View],
    spec: &Spec,
    (a_src_slot, a_dst_slot): (usize, usize),
    lists: Lists,
    values: &[f32],
) -> (Vec<f32>, SavedAttention) {
    let Lists {
        offsets,
        src,
        rows,
        rs,
        width,
    } = lists;
    let heads = hw.heads;
    let mut agg = vec![0.0; rows * width];
    let (hd_slot, wd_slot) = spec.dst.expect("attention needs the destination");
    let (hd, wd) = (&views[hd_slot], &views[wd_slot]);
    // a_src . (W h_j) per head, from the projected values.
    let a_src = hw.interleave(views[a_src_slot].s());
    let mut s_src = vec![0.0; rs * heads];
    for (s, v) in s_src
        .chunks_exact_mut(heads)
        .zip(values.chunks_exact(width))
    {
        hw.dots(v, &a_src, s);
    }
    let fold_dst = fold(wd.s(), views[a_dst_slot].s(), hd.cols(), heads, hw.c);
    let s_dst = product(rows, hd.cols(), heads, false, false).of(hd.s(), &fold_dst);
    let edges = src.len();
    let mut top = [0.0f32; MAX_HEADS];
    let mut alpha = vec![0.0; edges * heads];
    let mut pre = vec![0.0; edges * heads];
    // Logits, each destination's shifted by its largest per head: the same
    // softmax, no overflow.
    for i in 0..rows {
        let (lo, hi) = incoming(offsets, i);
        let sd = &s_dst[i * heads..][..heads];
        let top = &mut top[..heads];
        top.fill(f32::MIN);
        for e in lo..hi {
            let ss = &s_src[src[e] as usize * heads..][..heads];
            let p = &mut pre[e * heads..][..heads];
            for h in 0..heads {
                p[h] = ss[h] + sd[h];
                let l = leaky(p[h]);
                top[h] = if l > top[h] { l } else { top[h] };
            }
        }
        for e in lo..hi {
            let (p, a) = (&pre[e * heads..][..heads], &mut alpha[e * heads..][..heads]);
            for h in 0..heads {
                a[h] = leaky(p[h]) - top[h];
            }
        }
    }
    // One loop over every edge and head: vector code for any head count.
    for a in alpha.iter_mut() {
        *a = exp(*a);
    }
    for i in 0..rows {
        let (lo, hi) = incoming(offsets, i);
        let total = &mut top[..heads];
        total.fill(0.0);
        for e in lo..hi {
            for (t, a) in total.iter_mut().zip(&alpha[e * heads..][..heads]) {
                *t += a;
            }
        }
        for a in alpha[lo * heads..hi * heads].chunks_exact_mut(heads) {
            for (a, t) in a.iter_mut().zip(total.iter()) {
                *a /= t;
            }
        }
        hw.weighted_sum(
            &mut agg[i * width..][..width],
            &alpha[lo * heads..hi * heads],
            src[lo..hi].iter().map(|&j| j as usize),
            values,
        );
    }
    (
        agg,
        SavedAttention {
            a_src,
            alpha,
            pre,
            fold_dst,
        },
    )
}

/// dV [rs, width] from the aggregate's gradient `dagg`, through the weighted
/// sum, the softmax and the logits' LeakyReLU; the gradients of a_src,
/// a_dst, W_d and h_d go into `g`.
#[inline(always)]
pub(super) fn backward<const L: usize>(
    hw: Heads<L>,
    saved: &Saved,
    s: &SavedRelation,
    (a_src_slot, a_dst_slot): (usize, usize),
    lists: Lists,
    dagg: &[f32],
    g: &mut Grads,
) -> Vec<f32> {
    let Lists {
        offsets,
        src,
        rows,
        rs,
        width,
    } = lists;
    let (views, spec) = (&saved.views, &saved.spec);
    let SavedRelation {
        values,
        attention:
            SavedAttention {
                a_src,
                alpha,
                pre,
                fold_dst,
            },
        ..
    } = s;
    let heads = hw.heads;
    let c = hw.c;
    let mut dv = vec![0.0; rs * width];
    let (hd_slot, wd_slot) = spec.dst.expect("attention needs the destination");
    let mut ds_src = vec![0.0; rs * heads];
    let mut ds_dst = vec![0.0; rows * heads];
    let mut dalpha = [0.0f32; MAX_HEADS];
    let mut da = Vec::new();
    for i in 0..rows {
        let (lo, hi) = incoming(offsets, i);
        if lo == hi {
            continue;
        }
        let di = &dagg[i * width..][..width];
        // Through the weighted sum: to the values and to each weight.
        da.clear();
        da.resize((hi - lo) * heads, 0.0);
        for e in lo..hi {
            let j = src[e] as usize;
            let a = &alpha[e * heads..][..heads];
            hw.axpy(&mut dv[j * width..][..width], a, di);
            hw.dots(
                di,
                &values[j * width..][..width],
                &mut da[(e - lo) * heads..][..heads],
            );
        }
        // Through the softmax and the logits' LeakyReLU.
        let dalpha = &mut dalpha[..heads];
        dalpha.fill(0.0);
        for e in lo..hi {
            let (a, d) = (
                &alpha[e * heads..][..heads],
                &da[(e - lo) * heads..][..heads],
            );
            for h in 0..heads {
                dalpha[h] += a[h] * d[h];
            }
        }
        let dsd = &mut ds_dst[i * heads..][..heads];
        for e in lo..hi {
            let dss = &mut ds_src[src[e] as usize * heads..][..heads];
            let (a, d) = (
                &alpha[e * heads..][..heads],
                &da[(e - lo) * heads..][..heads],
            );
            let p = &pre[e * heads..][..heads];
            for h in 0..heads {
                let dp = a[h] * (d[h] - dalpha[h]) * leaky_slope(p[h]);
                dss[h] += dp;
                dsd[h] += dp;
            }
        }
    }
    // s_src = V a_src per head.
    for (dv, d) in dv.chunks_exact_mut(width).zip(ds_src.chunks_exact(heads)) {
        hw.axpy(dv, d, a_src);
    }
    let mut da_src = vec![0.0; width];
    hw.weighted_sum(&mut da_src, &ds_src, 0..rs, values);
    if let Some(ga) = g.slot(a_src_slot) {
        add(ga, &hw.deinterleave(da_src));
    }
    // s_dst = h_d (W_d a_dst) per head.
    let (hd, wd) = (&views[hd_slot], &views[wd_slot]);
    let fd = hd.cols();
    g.add_product(
        hd_slot,
        product(rows, heads, fd, false, true),
        &ds_dst,
        fold_dst,
    );
    if g.wants(wd_slot) || g.wants(a_dst_slot) {
        let dfold = product(fd, rows, heads, true, false).of(hd.s(), &ds_dst);
        let (w, a) = (wd.s(), views[a_dst_slot].s());
        if let Some(gw) = g.slot(wd_slot) {
            for f in 0..fd {
                for h in 0..heads {
                    let d = dfold[f * heads + h];
                    for k in h * c..(h + 1) * c {
                        gw[f * width + k] += d * a[k];
                    }
                }
            }
        }
        if let Some(ga) = g.slot(a_dst_slot) {
            for f in 0..fd {
                for h in 0..heads {
                    let d = dfold[f * heads + h];
                    for k in h * c..(h + 1) * c {
                        ga[k] += d * w[f * width + k];
                    }
                }
            }
        }
    }
    dv
}

/// e^x for x <= 88 (0 below -87.3), within 2 ulp: Cephes' expf, written
/// as plain arithmetic so that a loop of it becomes vector code (libm's
/// `expf` is one call per number) and gives the same bits in every build.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LO: f32 = -87.33654;
    let x = if x > 88.0 { 88.0 } else { x };
    let clamped = if x < LO { LO } else { x };
    // n = round(x / ln 2): adding 1.5 * 2^23 rounds to an integer, and
    // leaves n in the low bits of the sum.
    const MAGIC: f32 = 12_582_912.0;
    let shifted = clamped * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    // x - n ln 2, with ln 2 in two parts so the product is exact.
    let r = clamped - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * (r * r) + r + 1.0;
    // 2^n: n + 127 into the exponent field.
    let scale = f32::from_bits(
        shifted
            .to_bits()
            .wrapping_add(127u32.wrapping_sub(0x4B40_0000))
            << 23,
    );
    if x < LO { 0.0 } else { e * scale }
}

/// W [F, heads*C] with a [heads, C] gives [F, heads]: (W_h a_h) per head.
/// Each sum runs over k in order from zero, as `Iterator::sum` does; the
/// heads are the inner loop so that it is vector code, inlined into the
/// kernels' AVX2 build.
#[inline(always)]
fn fold(w: &[f32], a: &[f32], f: usize, heads: usize, c: usize) -> Vec<f32> {
    let width = heads * c;
    let mut out = Vec::with_capacity(f * heads);
    for w in w.chunks_exact(width).take(f) {
        let mut acc = [-0.0f32; MAX_HEADS];
        for k in 0..c {
            for h in 0..heads {
                acc[h] += w[h * c + k] * a[h * c + k];
            }
        }
        out.extend_from_slice(&acc[..heads]);
    }
    out
}

#[cfg(test)]
mod tests {
    /// The softmax's exp against the standard library's, over the range a
    /// shifted logit takes and beyond.
    #[test]
    fn exp_is_within_two_ulp_and_zero_far_below() {
        let mut worst = 0.0f64;
        for i in -88_000..=88_000 {
            let x = i as f32 / 1000.0;
            let (got, want) = (super::exp(x) as f64, (x as f64).exp());
            if x < -87.3 {
                continue;
            }
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 2.5e-7, "largest relative error {worst}");
        assert_eq!(super::exp(-87.5), 0.0);
        assert_eq!(super::exp(-1e30), 0.0);
        assert_eq!(super::exp(0.0), 1.0);
    }
}
