//! The bounded hand-off between the recorder's receiving loop and its writer thread.
//!
//! The receiving loop copies each sample (header and payload bytes) into a buffer from a pool
//! and queues it; when the bytes in flight would exceed the budget, or the queue is full, the
//! sample is dropped and counted: a slow disk costs recorded samples, never the pipeline's
//! time (the subscriber is drained at once either way). Buffers come back from the writer for
//! reuse, so after warm-up nothing is allocated per sample.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};

/// Counters of one recorded topic (shared by the receiving loop and the writer).
#[derive(Debug, Default)]
pub struct TopicCounters {
    /// Samples received from the topic.
    pub received: AtomicU64,
    /// Samples written to a file.
    pub written: AtomicU64,
    /// Samples dropped because the writer was behind (queue full).
    pub dropped_queue: AtomicU64,
    /// Samples dropped because the size limit stopped the recording.
    pub dropped_limit: AtomicU64,
    /// Frames the topic's frame ids skipped between two received samples (frames the
    /// pipeline itself skipped, or a subscriber queue that overflowed).
    pub frame_gaps: AtomicU64,
}

impl TopicCounters {
    /// A snapshot: received, written, dropped (queue), dropped (limit), frame gaps.
    pub fn snapshot(&self) -> [u64; 5] {
        [
            self.received.load(Ordering::Relaxed),
            self.written.load(Ordering::Relaxed),
            self.dropped_queue.load(Ordering::Relaxed),
            self.dropped_limit.load(Ordering::Relaxed),
            self.frame_gaps.load(Ordering::Relaxed),
        ]
    }
}

/// One queued sample.
#[derive(Debug)]
pub struct Queued {
    /// Index of the topic in the recorder's topic list.
    pub topic: usize,
    /// MCAP log time (ns).
    pub log_time: u64,
    /// MCAP publish time (ns).
    pub publish_time: u64,
    /// Header bytes then payload bytes.
    pub bytes: Vec<u8>,
}

/// The receiving side.
#[derive(Debug)]
pub struct QueueTx {
    tx: SyncSender<Queued>,
    free: Receiver<Vec<u8>>,
    spare: Vec<Vec<u8>>,
    in_flight: Arc<AtomicUsize>,
    budget: usize,
}

/// The writer side.
#[derive(Debug)]
pub struct QueueRx {
    /// Queued samples, in arrival order.
    pub rx: Receiver<Queued>,
    free: SyncSender<Vec<u8>>,
    in_flight: Arc<AtomicUsize>,
}

/// A queue holding at most `budget` bytes and `slots` samples.
pub fn bounded(budget: usize, slots: usize) -> (QueueTx, QueueRx) {
    let (tx, rx) = std::sync::mpsc::sync_channel(slots.max(1));
    let (free_tx, free_rx) = std::sync::mpsc::sync_channel(slots.max(1) + 1);
    let in_flight = Arc::new(AtomicUsize::new(0));
    (
        QueueTx {
            tx,
            free: free_rx,
            spare: Vec::with_capacity(slots.max(1) + 1),
            in_flight: Arc::clone(&in_flight),
            budget,
        },
        QueueRx {
            rx,
            free: free_tx,
            in_flight,
        },
    )
}

impl QueueTx {
    /// Queues the concatenation of `parts`; false (and nothing queued) when the budget or the
    /// queue is full, or the writer is gone.
    pub fn push(
        &mut self,
        topic: usize,
        log_time: u64,
        publish_time: u64,
        parts: &[&[u8]],
    ) -> bool {
        let n: usize = parts.iter().map(|p| p.len()).sum();
        if self.in_flight.load(Ordering::Acquire) + n > self.budget {
            return false;
        }
        while let Ok(b) = self.free.try_recv() {
            self.spare.push(b);
        }
        // The largest spare buffer: it most likely holds `n` without growing.
        let pick = (0..self.spare.len()).max_by_key(|&i| self.spare[i].capacity());
        let mut bytes = pick.map(|i| self.spare.swap_remove(i)).unwrap_or_default();
        bytes.clear();
        for p in parts {
            bytes.extend_from_slice(p);
        }
        self.in_flight.fetch_add(n, Ordering::AcqRel);
        match self.tx.try_send(Queued {
            topic,
            log_time,
            publish_time,
            bytes,
        }) {
            Ok(()) => true,
            Err(TrySendError::Full(q) | TrySendError::Disconnected(q)) => {
                self.in_flight.fetch_sub(n, Ordering::AcqRel);
                self.spare.push(q.bytes);
                false
            }
        }
    }
}

impl QueueRx {
    /// Gives a written sample's buffer back for reuse.
    pub fn recycle(&self, q: Queued) {
        self.in_flight.fetch_sub(q.bytes.len(), Ordering::AcqRel);
        // A full pool just frees the buffer.
        let _ = self.free.try_send(q.bytes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_and_the_slots_bound_the_queue_and_buffers_are_reused() {
        let (mut tx, rx) = bounded(10, 4);
        assert!(tx.push(0, 1, 1, &[&[1, 2], &[3, 4]]));
        assert!(tx.push(1, 2, 2, &[&[5; 6]]));
        // 4 + 6 bytes in flight: one more byte exceeds the budget.
        assert!(!tx.push(1, 3, 3, &[&[9]]));
        let q = rx.rx.recv().unwrap();
        assert_eq!((q.topic, q.bytes.as_slice()), (0, &[1u8, 2, 3, 4][..]));
        let ptr = q.bytes.as_ptr();
        rx.recycle(q);
        assert!(tx.push(0, 4, 4, &[&[7, 7]]));
        let q2 = rx.rx.recv().unwrap();
        assert_eq!(q2.bytes, [5; 6]);
        let q3 = rx.rx.recv().unwrap();
        assert_eq!(
            (q3.bytes.as_slice(), q3.bytes.as_ptr()),
            (&[7u8, 7][..], ptr)
        );
        let (mut tx, _rx) = bounded(1000, 1);
        assert!(tx.push(0, 0, 0, &[&[1]]));
        assert!(!tx.push(0, 0, 0, &[&[1]]), "one slot");
    }
}
