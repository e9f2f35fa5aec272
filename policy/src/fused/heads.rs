//! The kernels' layout of a layer's width, heads interleaved, and the
//! loops over it.

/// The most lanes a run of interleaved columns has (the most heads a layer may have).
pub(super) const MAX_HEADS: usize = 64;

/// How the kernels lay out a layer's width: heads interleaved, column
/// k * heads + h holding head h's k-th feature (burn's tensors hold each
/// head's columns together). Then a run of `lanes` columns holds features of
/// every head, one per-head weight spread over the run scales it, and a
/// per-head dot product is a sum of lanes: every loop over the width is a
/// loop over whole vectors, whatever the head count.
#[derive(Clone, Copy)]
pub(super) struct Heads<const L: usize> {
    pub(super) heads: usize,
    /// Features per head.
    pub(super) c: usize,
    /// Columns per run (at most L): 8 (a vector of AVX) where the heads
    /// divide it, else the heads.
    pub(super) lanes: usize,
}

impl Heads<MAX_HEADS> {
    pub(super) fn new(heads: usize, width: usize) -> Heads<MAX_HEADS> {
        assert!(
            (1..=MAX_HEADS).contains(&heads) && width.is_multiple_of(heads),
            "a layer of width {width} with {heads} heads: 1..={MAX_HEADS} heads that divide the width"
        );
        let lanes = if 8 % heads == 0 && width.is_multiple_of(8) {
            8
        } else {
            heads
        };
        Heads {
            heads,
            c: width / heads,
            lanes,
        }
    }

    /// The networks' head counts as constants the compiler sees (with
    /// lanes of one vector), so that their loops become vector code.
    #[inline(always)]
    pub(super) fn one_vector(self, heads: usize) -> Heads<8> {
        Heads {
            heads,
            c: self.c,
            lanes: 8,
        }
    }
}

impl<const L: usize> Heads<L> {
    /// x [rows, heads * c], each head's columns together, interleaved.
    #[inline(always)]
    pub(super) fn interleave(self, x: &[f32]) -> Vec<f32> {
        let (heads, c) = (self.heads, self.c);
        if heads == 1 {
            return x.to_vec();
        }
        let width = heads * c;
        let mut out = vec![0.0; x.len()];
        for (o, x) in out.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
            for h in 0..heads {
                for k in 0..c {
                    o[k * heads + h] = x[h * c + k];
                }
            }
        }
        out
    }

    /// Interleaved rows back in burn's layout.
    #[inline(always)]
    pub(super) fn deinterleave(self, x: Vec<f32>) -> Vec<f32> {
        let (heads, c) = (self.heads, self.c);
        if heads == 1 {
            return x;
        }
        let width = heads * c;
        let mut out = vec![0.0; x.len()];
        for (o, x) in out.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
            for k in 0..c {
                for h in 0..heads {
                    o[h * c + k] = x[k * heads + h];
                }
            }
        }
        out
    }

    /// One weight per head spread over a run: lane l gets head l % heads.
    #[inline(always)]
    fn spread(self, w: &[f32]) -> [f32; L] {
        let mut s = [0.0; L];
        for l in 0..self.lanes {
            s[l] = w[l % self.heads];
        }
        s
    }

    /// y += w_h x per head, over an interleaved row.
    #[inline(always)]
    pub(super) fn axpy(self, y: &mut [f32], w: &[f32], x: &[f32]) {
        let lanes = self.lanes;
        let s = self.spread(w);
        for (y, x) in y.chunks_exact_mut(lanes).zip(x.chunks_exact(lanes)) {
            // A run's loads before its stores: the compiler cannot tell that
            // y and x never overlap, and this way it need not.
            let (mut t, mut v) = ([0.0f32; L], [0.0f32; L]);
            t[..lanes].copy_from_slice(y);
            v[..lanes].copy_from_slice(x);
            for l in 0..lanes {
                t[l] += s[l] * v[l];
            }
            y.copy_from_slice(&t[..lanes]);
        }
    }

    /// dst = sum over k of w_k x_{rows_k}, per head (w: [k, heads]; x: rows
    /// of the width). Run by run, so that each run's sum stays in a register
    /// across the rows; the rows are added in order.
    #[inline(always)]
    pub(super) fn weighted_sum(
        self,
        dst: &mut [f32],
        w: &[f32],
        rows: impl Iterator<Item = usize> + Clone,
        x: &[f32],
    ) {
        let (lanes, heads) = (self.lanes, self.heads);
        let width = dst.len();
        for (m, d) in dst.chunks_exact_mut(lanes).enumerate() {
            let mut acc = [0.0f32; L];
            for (w, j) in w.chunks_exact(heads).zip(rows.clone()) {
                let s = self.spread(w);
                let v = &x[j * width + m * lanes..][..lanes];
                for l in 0..lanes {
                    acc[l] += s[l] * v[l];
                }
            }
            d.copy_from_slice(&acc[..lanes]);
        }
    }

    /// out_h = x_h . y_h per head of two interleaved rows, summed in a
    /// fixed order (lane sums, then the lanes of each head in turn).
    #[inline(always)]
    pub(super) fn dots(self, x: &[f32], y: &[f32], out: &mut [f32]) {
        let lanes = self.lanes;
        let mut acc = [0.0f32; L];
        for (x, y) in x.chunks_exact(lanes).zip(y.chunks_exact(lanes)) {
            for l in 0..lanes {
                acc[l] += x[l] * y[l];
            }
        }
        for (h, o) in out.iter_mut().enumerate().take(self.heads) {
            *o = acc[h..lanes].iter().step_by(self.heads).sum();
        }
    }
}
