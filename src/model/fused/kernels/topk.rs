//! Top-k selection: the kNN's 9 neighbours, GCGT's sample and the DS blocks' keep.

use std::cmp::Ordering;

use super::param::Real;

/// The `k` largest entries of `row`, largest first, ties by lower index.
#[inline(always)]
pub fn top_k_of<T: Real>(row: &[T], k: usize, idx: &mut Vec<u32>) {
    idx.clear();
    if k == 0 {
        return;
    }
    if k <= 32 && row.len() > 4 * k {
        return top_k_small(row, k, idx);
    }
    idx.extend(0..row.len() as u32);
    let cmp = |a: &u32, b: &u32| {
        row[*b as usize]
            .total_order(&row[*a as usize])
            .then_with(|| a.cmp(b))
    };
    if k < idx.len() {
        idx.select_nth_unstable_by(k, cmp);
        idx.truncate(k);
    }
    idx.sort_unstable_by(cmp);
}

/// Small k (the kNN's 9): one scan keeping the best k in order. Entries are visited by
/// increasing index, so a later entry displaces a kept one only when strictly larger,
/// which keeps the lower index first among equals.
#[inline(always)]
fn top_k_small<T: Real>(row: &[T], k: usize, idx: &mut Vec<u32>) {
    let mut vals: Vec<T> = Vec::with_capacity(k + 1);
    const LANES: usize = 16;
    for (c, chunk) in row.chunks(LANES).enumerate() {
        // Once k values are kept, only entries that are not strictly below the k-th can
        // enter: a vectorised test marks them, and the exact scan visits just those
        // (usually none, or one, of the 16).
        let mut mask: u32 = if vals.len() == k {
            let kth = vals[k - 1];
            let mut m = 0;
            for (o, &v) in chunk.iter().enumerate() {
                // Negated on purpose: a NaN is not "below" and takes the exact path.
                #[allow(clippy::neg_cmp_op_on_partial_ord)]
                {
                    m |= u32::from(!(v < kth)) << o;
                }
            }
            m
        } else {
            (1u32 << chunk.len()) - 1
        };
        while mask != 0 {
            let o = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            let v = chunk[o];
            if vals.len() == k && v.total_order(&vals[k - 1]) != Ordering::Greater {
                continue;
            }
            // After every kept value that is >= v.
            let at = vals.partition_point(|u| u.total_order(&v) != Ordering::Less);
            vals.insert(at, v);
            idx.insert(at, (c * LANES + o) as u32);
            if vals.len() > k {
                vals.pop();
                idx.pop();
            }
        }
    }
}
