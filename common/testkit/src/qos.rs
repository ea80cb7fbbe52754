//! Topic settings for monitor tests: one publisher, one subscriber, one sample, with the
//! deadline and data age under test (the only fields the input monitors read).

use std::time::Duration;

use aligndrive_contracts::TopicQos;

/// A single-sample [`TopicQos`] with an arrival `deadline_ms` and a maximum data age
/// `max_age_ms`.
pub fn monitor_qos(deadline_ms: u64, max_age_ms: u64) -> TopicQos {
    TopicQos {
        max_publishers: 1,
        max_subscribers: 1,
        max_nodes: 2,
        buffer: 1,
        borrowed: 1,
        history: 0,
        max_loaned: 1,
        slice_len: 1,
        chunk_bytes: 1,
        deadline: Some(Duration::from_millis(deadline_ms)),
        max_age: Some(Duration::from_millis(max_age_ms)),
    }
}
