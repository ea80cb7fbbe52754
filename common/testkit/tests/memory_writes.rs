//! [`Snapshot`] sees a write into a heap buffer and not one into an excluded buffer. Its own
//! test binary with one test: another test's threads would write meanwhile (the unit tests of
//! this crate run in parallel).

use std::collections::HashSet;

use aligndrive_testkit::memory_writes::{Snapshot, range_of};

#[test]
fn a_write_into_a_heap_buffer_is_counted_and_an_excluded_one_is_not() {
    let mut counted = vec![0u8; 1 << 16];
    let mut excluded = vec![0u8; 1 << 16];
    let mut s = Snapshot::take(&[range_of(&excluded)]).unwrap();
    for (i, v) in counted.iter_mut().enumerate().take(10_000) {
        *v = (i % 255 + 1) as u8;
    }
    excluded.fill(7);
    counted[20_000..20_004].copy_from_slice(&0xdead_beef_u32.to_ne_bytes());
    std::hint::black_box((&counted, &excluded));
    let c = s.changed(&HashSet::from([0xdead_beef]));
    // The word in the buffer, and maybe a spilled copy of the constant on the stack.
    assert!((1..=3).contains(&c.marked_words), "{c:?}");
    // The 10 000 bytes, plus what this test's stack and the harness touched; the 64 KiB
    // of the excluded buffer would exceed the bound.
    assert!(c.bytes >= 10_004 && c.bytes < 10_000 + 32 * 1024, "{c:?}");
    assert_eq!(c.unmapped_ranges, 0);
}
