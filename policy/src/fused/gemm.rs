//! The matrix products, by the gemm crate (the one burn's CPU backend uses).

/// Where gemm writes c [m, n] = a [m, k] b [k, n] (or adds to it, `acc`);
/// `ta` / `tb`: a is stored as [k, m] / b as [n, k] (row-major throughout),
/// so transposes cost nothing.
#[derive(Clone, Copy)]
pub(super) struct Product {
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
}

impl Product {
    /// c += a b
    pub(super) fn add_to(self, c: &mut [f32], a: &[f32], b: &[f32]) {
        assert!(c.len() >= self.m * self.n);
        // SAFETY: c holds the m*n elements (checked above).
        unsafe { self.run(c.as_mut_ptr(), a, b, true) }
    }

    /// a b in a new buffer, written once (not zeroed first).
    pub(super) fn of(self, a: &[f32], b: &[f32]) -> Vec<f32> {
        let len = self.m * self.n;
        let mut c = Vec::with_capacity(len);
        // SAFETY: the buffer has room for m*n elements, and gemm (which does
        // not read c when not accumulating) writes every one of them.
        unsafe {
            self.run(c.as_mut_ptr(), a, b, false);
            c.set_len(len);
        }
        c
    }

    /// SAFETY: c points to m*n writable elements (initialised where `acc`).
    unsafe fn run(self, c: *mut f32, a: &[f32], b: &[f32], acc: bool) {
        let Product { m, k, n, ta, tb } = self;
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            if !acc {
                // SAFETY: as the caller promises.
                unsafe { std::ptr::write_bytes(c, 0, m * n) };
            }
            return;
        }
        assert!(a.len() >= m * k && b.len() >= k * n);
        let (a_rs, a_cs) = if ta { (1, m as isize) } else { (k as isize, 1) };
        let (b_rs, b_cs) = if tb { (1, k as isize) } else { (n as isize, 1) };
        // SAFETY: a and b hold the m*k and k*n elements these strides reach
        // (checked above), c the m*n the caller promises.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c,
                1,
                n as isize,
                acc,
                a.as_ptr(),
                a_cs,
                a_rs,
                b.as_ptr(),
                b_cs,
                b_rs,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
}

/// The product of a [m, k] and b [k, n], with a or b stored transposed.
pub(super) fn product(m: usize, k: usize, n: usize, ta: bool, tb: bool) -> Product {
    Product { m, k, n, ta, tb }
}
