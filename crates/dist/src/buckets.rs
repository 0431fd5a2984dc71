//! Gradient buckets: consecutive tensors of one dtype and device grouped up to a byte size, so
//! that a step's gradients go out in a few large collectives (~25 MB each, DDP's default)
//! instead of hundreds of small ones, and never as one copy of the whole model.

use tch::{Device, Kind, Tensor};

/// DDP's default bucket size.
pub const DEFAULT_BUCKET_BYTES: usize = 25 * 1024 * 1024;

/// The tensors' indices, grouped: each group is consecutive, of one dtype and device, and at
/// most `max_bytes` unless a single tensor is larger (it is then a group alone).
pub fn plan(tensors: &[Tensor], max_bytes: usize) -> Vec<Vec<usize>> {
    let meta: Vec<(Kind, Device, usize)> = tensors
        .iter()
        .map(|t| {
            (
                t.kind(),
                t.device(),
                t.numel() * t.kind().elt_size_in_bytes(),
            )
        })
        .collect();
    plan_sizes(&meta, max_bytes)
}

fn plan_sizes<K: PartialEq + Copy, D: PartialEq + Copy>(
    meta: &[(K, D, usize)],
    max_bytes: usize,
) -> Vec<Vec<usize>> {
    let mut out: Vec<Vec<usize>> = Vec::new();
    let mut bytes = 0usize;
    for (i, &(kind, device, size)) in meta.iter().enumerate() {
        let fits = out.last().is_some_and(|b| {
            let (k, d, _) = meta[b[0]];
            k == kind && d == device && bytes + size <= max_bytes
        });
        if fits {
            out.last_mut().expect("a bucket").push(i);
            bytes += size;
        } else {
            out.push(vec![i]);
            bytes = size;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::plan_sizes;

    #[test]
    fn buckets_are_consecutive_one_kind_and_bounded() {
        let m = [
            ('f', 0, 10),
            ('f', 0, 10),
            ('f', 0, 10),
            ('b', 0, 5),
            ('b', 0, 50),
            ('f', 1, 1),
        ];
        assert_eq!(
            plan_sizes(&m, 25),
            vec![vec![0, 1], vec![2], vec![3], vec![4], vec![5]]
        );
        assert_eq!(plan_sizes(&m[..3], 1000), vec![vec![0, 1, 2]]);
        assert!(plan_sizes::<char, i32>(&[], 10).is_empty());
    }
}
