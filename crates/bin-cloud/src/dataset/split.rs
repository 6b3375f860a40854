//! Scene-level train/val/test splitting: no scene lands in two splits.

use std::collections::{BTreeMap, BTreeSet};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::json::{DatasetEntry, DatasetJson};
use crate::error::CloudError;

/// How many scenes go to test and val, and the shuffle seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneSplit {
    /// Scenes in the test split.
    pub test_scenes: usize,
    /// Scenes in the val split.
    pub val_scenes: usize,
    /// Seed of the scene shuffle.
    pub seed: u64,
}

/// Sorted distinct scenes (`dir`) of some entries.
pub fn scenes<'a>(entries: impl IntoIterator<Item = &'a DatasetEntry>) -> Vec<String> {
    entries
        .into_iter()
        .map(|e| e.dir.clone())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// Splits entries by scene: the distinct scenes (sorted by name) are shuffled with a
/// ChaCha8 RNG seeded by `split.seed`; the first `test_scenes` go to test, the next
/// `val_scenes` to val, the rest to train. Entries keep their input order inside each split.
/// An error if fewer than `test_scenes + val_scenes + 1` scenes exist (train would be empty).
pub fn split_by_scene(
    entries: Vec<DatasetEntry>,
    split: SceneSplit,
) -> Result<DatasetJson, CloudError> {
    let mut names = scenes(&entries);
    let needed = split.test_scenes + split.val_scenes + 1;
    if names.len() < needed {
        return Err(CloudError::InvalidArgument(format!(
            "{} test + {} val scenes leave no training scene: the dataset has {} scenes ({})",
            split.test_scenes,
            split.val_scenes,
            names.len(),
            names.join(", ")
        )));
    }
    names.shuffle(&mut ChaCha8Rng::seed_from_u64(split.seed));
    let mut which: BTreeMap<String, u8> = BTreeMap::new();
    for (i, n) in names.into_iter().enumerate() {
        let s = if i < split.test_scenes {
            2
        } else if i < split.test_scenes + split.val_scenes {
            1
        } else {
            0
        };
        which.insert(n, s);
    }
    let mut out = DatasetJson::default();
    for e in entries {
        match which.get(&e.dir) {
            Some(2) => out.test.push(e),
            Some(1) => out.val.push(e),
            _ => out.train.push(e),
        }
    }
    Ok(out)
}

/// Scenes that appear in more than one split, with the splits they appear in.
pub fn shared_scenes(d: &DatasetJson) -> Vec<(String, Vec<&'static str>)> {
    let mut seen: BTreeMap<String, Vec<&'static str>> = BTreeMap::new();
    for (name, entries) in d.splits() {
        for s in scenes(entries) {
            seen.entry(s).or_default().push(name);
        }
    }
    seen.into_iter().filter(|(_, v)| v.len() > 1).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entries() -> Vec<DatasetEntry> {
        (0..40)
            .map(|i| {
                DatasetEntry::new(
                    format!("scene{}", i % 7),
                    format!("{i}.exr"),
                    0,
                    [[0.0; 4]; 4],
                )
            })
            .collect()
    }

    #[test]
    fn disjoint_seeded_and_complete() {
        let s = SceneSplit {
            test_scenes: 2,
            val_scenes: 1,
            seed: 5,
        };
        let a = split_by_scene(entries(), s).unwrap();
        let b = split_by_scene(entries(), s).unwrap();
        assert_eq!(a, b);
        assert!(shared_scenes(&a).is_empty());
        assert_eq!(scenes(&a.test).len(), 2);
        assert_eq!(scenes(&a.val).len(), 1);
        assert_eq!(scenes(&a.train).len(), 4);
        assert_eq!(a.train.len() + a.val.len() + a.test.len(), 40);
        let seeds_differ = (0..20u64).any(|seed| {
            split_by_scene(entries(), SceneSplit { seed, ..s })
                .unwrap()
                .test
                != a.test
        });
        assert!(seeds_differ);
        assert!(split_by_scene(
            entries(),
            SceneSplit {
                test_scenes: 4,
                val_scenes: 3,
                seed: 0
            }
        )
        .is_err());
    }
}
