//! Rectangular linear assignment with forbidden pairs, on top of `lsap`
//! (the Jonker-Volgenant variant scipy's linear_sum_assignment uses, Crouse
//! 2016).
//!
//! Forbidden pairs (infinite cost) are priced at a finite M so large that one
//! more feasible pair always beats any saving in cost: the result is the
//! cheapest among the matchings with the most feasible pairs. Where scipy
//! finds a feasible full matching the two agree; where none exists scipy
//! refuses, and this still assigns every pair it can.

/// `cost` is row-major `rows x cols`; `f64::INFINITY` forbids a pair.
/// Returns, for each row, its column or `None`.
pub fn solve(rows: usize, cols: usize, cost: &[f64]) -> Vec<Option<usize>> {
    assert_eq!(cost.len(), rows * cols, "cost matrix must be rows x cols");
    let mut out = vec![None; rows];
    if rows == 0 || cols == 0 {
        return out;
    }
    let bound = cost
        .iter()
        .filter(|c| c.is_finite())
        .fold(0.0f64, |m, c| m.max(c.abs()));
    if !cost.iter().any(|c| c.is_finite()) {
        return out;
    }
    let r = rows.min(cols) as f64;
    let big = (2.0 * r + 1.0) * bound + 1.0;
    let priced: Vec<f64> = cost
        .iter()
        .map(|&c| if c.is_finite() { c } else { big })
        .collect();
    let (row_ind, col_ind) = lsap::solve(rows, cols, &priced, false)
        .expect("a finite cost matrix always has a solution");
    for (r, c) in row_ind.into_iter().zip(col_ind) {
        if cost[r * cols + c].is_finite() {
            out[r] = Some(c);
        }
    }
    out
}

/// Number of pairs and their total cost.
pub fn score(cols: usize, cost: &[f64], assignment: &[Option<usize>]) -> (usize, f64) {
    assignment
        .iter()
        .enumerate()
        .filter_map(|(r, c)| c.map(|c| cost[r * cols + c]))
        .fold((0, 0.0), |(n, s), c| (n + 1, s + c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Every partial injective assignment: the most pairs, then the least cost.
    fn brute_force(rows: usize, cols: usize, cost: &[f64]) -> (usize, f64) {
        #[allow(clippy::too_many_arguments)] // the recursion's whole state
        fn go(
            r: usize,
            rows: usize,
            cols: usize,
            cost: &[f64],
            used: &mut Vec<bool>,
            n: usize,
            s: f64,
            best: &mut (usize, f64),
        ) {
            if r == rows {
                if n > best.0 || (n == best.0 && s < best.1) {
                    *best = (n, s);
                }
                return;
            }
            go(r + 1, rows, cols, cost, used, n, s, best);
            for c in 0..cols {
                let x = cost[r * cols + c];
                if !used[c] && x.is_finite() {
                    used[c] = true;
                    go(r + 1, rows, cols, cost, used, n + 1, s + x, best);
                    used[c] = false;
                }
            }
        }
        let mut best = (0, 0.0);
        go(
            0,
            rows,
            cols,
            cost,
            &mut vec![false; cols],
            0,
            0.0,
            &mut best,
        );
        best
    }

    fn matrix() -> impl Strategy<Value = (usize, usize, Vec<f64>)> {
        (1usize..=5, 1usize..=5).prop_flat_map(|(r, c)| {
            let cell = prop_oneof![
                4 => (-30.0f64..30.0).prop_map(|x| x),
                1 => Just(f64::INFINITY),
            ];
            (Just(r), Just(c), proptest::collection::vec(cell, r * c))
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn optimal_against_brute_force((rows, cols, cost) in matrix()) {
            let a = solve(rows, cols, &cost);
            // A valid partial assignment: feasible pairs, each column once.
            let mut used = vec![false; cols];
            for (r, c) in a.iter().enumerate() {
                if let Some(c) = *c {
                    prop_assert!(cost[r * cols + c].is_finite());
                    prop_assert!(!used[c]);
                    used[c] = true;
                }
            }
            let (n, s) = score(cols, &cost, &a);
            let (bn, bs) = brute_force(rows, cols, &cost);
            prop_assert_eq!(n, bn);
            prop_assert!((s - bs).abs() < 1e-6, "solver {} vs brute force {}", s, bs);
        }
    }

    #[test]
    fn tall_wide_and_hopeless_matrices() {
        // More rows than columns: the two cheapest rows win the columns.
        let a = solve(3, 2, &[5.0, 9.0, 1.0, 8.0, 7.0, 2.0]);
        assert_eq!(a, vec![None, Some(0), Some(1)]);
        // More columns than rows.
        let a = solve(1, 3, &[4.0, -1.0, 2.0]);
        assert_eq!(a, vec![Some(1)]);
        // Nothing feasible.
        let inf = f64::INFINITY;
        assert_eq!(solve(2, 2, &[inf, inf, inf, inf]), vec![None, None]);
        // A costly feasible pair still beats leaving a row out.
        let a = solve(2, 2, &[0.0, inf, 0.0, 1000.0]);
        assert_eq!(a, vec![Some(0), Some(1)]);
    }
}
