//! Named tensors packed back to back in one flat `[f32]` buffer: the layout every stage's output
//! block (perception, drive path, longitudinal, selection) is carved from, so a producer writes
//! each tensor once, straight into the loaned sample.

/// One named tensor of a packed layout.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorEntry {
    /// Name (the stage's output name).
    pub name: &'static str,
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Offset (in f32 values) into the flat buffer.
    pub offset: usize,
    /// Number of values.
    pub len: usize,
}

/// Packs `tensors` (name, shape) in order: the entries and the total number of values.
pub fn pack(
    tensors: impl IntoIterator<Item = (&'static str, Vec<usize>)>,
) -> (Vec<TensorEntry>, usize) {
    let mut offset = 0;
    let entries = tensors
        .into_iter()
        .map(|(name, shape)| {
            let len = shape.iter().product();
            let e = TensorEntry {
                name,
                shape,
                offset,
                len,
            };
            offset += len;
            e
        })
        .collect();
    (entries, offset)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_follow_each_other() {
        let (e, total) = pack([("a", vec![2, 3]), ("b", vec![1]), ("c", vec![4])]);
        assert_eq!(total, 11);
        assert_eq!(
            e.iter().map(|e| (e.offset, e.len)).collect::<Vec<_>>(),
            [(0, 6), (6, 1), (7, 4)]
        );
    }
}
