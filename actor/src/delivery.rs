//! Delivery that loses nothing: the actor numbers the episodes it publishes, keeps each one until
//! the replay acknowledges it, and sends again what the replay does not have.
//!
//! A `put` that returns has only queued the bytes in the actor's zenoh session: a session closed
//! with episodes still queued loses them, and so does a link that drops while they travel. So an
//! episode counts as published once the replay's acknowledgement ([`AckReply`], the
//! `tap/<run>/replay/ack` queryable) says it reached the replay's log. Numbers run from 0 per
//! actor process ([`Episode::incarnation`] tells the processes of one actor id apart), the
//! replay stores a resent episode once, and the [`Outbox`] keeps what is unacknowledged, in the
//! order sent, bounded by [`MAX_HELD`] episodes and [`MAX_HELD_BYTES`].
//!
//! # When to send again
//! zenoh delivers one publisher's puts in order, so an episode the replay lacks while it has a
//! later one was lost: it goes again after [`RESEND_GAP_AFTER`]. An episode with nothing later
//! acknowledged may only be waiting in a busy replay's queue, and a resend would add to that
//! queue: it goes again after [`RESEND_TAIL_AFTER`], or at once to a new replay process (what
//! had not reached the old one's log is gone).

use std::collections::VecDeque;
use std::time::{Duration, Instant};
use tap_proto::{encode, AckReply, Episode};
use zenoh::bytes::ZBytes;

/// How often an actor with unacknowledged episodes asks the replay what it has.
pub const ACK_EVERY: Duration = Duration::from_millis(250);

/// An episode missing below one the replay has is sent again this long after it was sent (the
/// replay has had time to store it, and a later one got through).
pub const RESEND_GAP_AFTER: Duration = Duration::from_secs(1);

/// An episode with nothing later acknowledged is sent again this long after it was sent. With 64
/// actors on 2 cores, acknowledgements came more than 3 s late often enough that a 3 s bound
/// resent 4,999 of 4.39 M episodes that had not been lost (`deploy/load-actors.sh`).
pub const RESEND_TAIL_AFTER: Duration = Duration::from_secs(10);

/// Most unacknowledged episodes an actor holds before it stops taking new ones.
pub const MAX_HELD: usize = 4096;

/// Most bytes of unacknowledged episodes an actor holds before it stops taking new ones (at
/// least one episode is always taken).
pub const MAX_HELD_BYTES: usize = 64 << 20;

/// One sent, unacknowledged episode.
struct Unacked {
    seq: u64,
    frame: ZBytes,
    bytes: usize,
    sent_at: Instant,
    /// The replay process it was last sent to (the actor's count of replay tokens seen).
    replay_epoch: u64,
}

/// The episodes an actor process has sent and the replay has not acknowledged yet.
pub struct Outbox {
    incarnation: u64,
    next_seq: u64,
    held: VecDeque<Unacked>,
    held_bytes: usize,
    resent: u64,
    /// One past the highest number the replay has acknowledged (0: none).
    acked_end: u64,
}

impl Outbox {
    /// An empty outbox for the process `incarnation`.
    pub fn new(incarnation: u64) -> Self {
        Self {
            incarnation,
            next_seq: 0,
            held: VecDeque::new(),
            held_bytes: 0,
            resent: 0,
            acked_end: 0,
        }
    }

    /// This process's incarnation.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Numbers `episode` as the next one sent and encodes it: the frame to put, kept (a cheap
    /// reference to the same bytes) until acknowledged; `replay_epoch` names the replay process
    /// it goes to (a count of the replay processes seen).
    pub fn send(&mut self, episode: &mut Episode, now: Instant, replay_epoch: u64) -> ZBytes {
        episode.episode_id = self.next_seq;
        episode.incarnation = self.incarnation;
        let frame = encode(episode);
        let bytes = frame.len();
        let frame = ZBytes::from(frame);
        self.held.push_back(Unacked {
            seq: self.next_seq,
            frame: frame.clone(),
            bytes,
            sent_at: now,
            replay_epoch,
        });
        self.held_bytes += bytes;
        self.next_seq += 1;
        frame
    }

    /// Drops what `ack` says the replay has; returns how many episodes that acknowledged.
    pub fn acknowledge(&mut self, ack: &AckReply) -> u64 {
        let highest = ack.beyond.last().map_or(ack.received, |&n| n + 1);
        self.acked_end = self.acked_end.max(highest);
        let before = self.held.len();
        let mut beyond = ack.beyond.iter().peekable();
        self.held.retain(|u| {
            if u.seq < ack.received {
                return false;
            }
            while beyond.next_if(|&&n| n < u.seq).is_some() {}
            beyond.peek().is_none_or(|&&n| n != u.seq)
        });
        self.held_bytes = self.held.iter().map(|u| u.bytes).sum();
        (before - self.held.len()) as u64
    }

    /// The unacknowledged frames to send again now (the module's doc says which), marked as
    /// sent now to the replay process `replay_epoch`.
    pub fn due(&mut self, now: Instant, replay_epoch: u64) -> Vec<ZBytes> {
        let mut frames = Vec::new();
        let acked_end = self.acked_end;
        for u in &mut self.held {
            let waited = now.saturating_duration_since(u.sent_at);
            let lost = if u.seq < acked_end {
                waited >= RESEND_GAP_AFTER
            } else {
                u.replay_epoch != replay_epoch || waited >= RESEND_TAIL_AFTER
            };
            if lost {
                u.replay_epoch = replay_epoch;
                u.sent_at = now;
                frames.push(u.frame.clone());
            }
        }
        self.resent += frames.len() as u64;
        frames
    }

    /// Whether the outbox holds as much as it may: take no new episode until acknowledgements
    /// make room.
    pub fn is_full(&self) -> bool {
        !self.held.is_empty() && (self.held.len() >= MAX_HELD || self.held_bytes >= MAX_HELD_BYTES)
    }

    /// Whether every episode sent has been acknowledged.
    pub fn is_empty(&self) -> bool {
        self.held.is_empty()
    }

    /// Episodes sent (each counted once, however often it was resent).
    pub fn sent(&self) -> u64 {
        self.next_seq
    }

    /// Episodes the replay has acknowledged.
    pub fn delivered(&self) -> u64 {
        self.next_seq - self.held.len() as u64
    }

    /// Unacknowledged episodes.
    pub fn unacknowledged(&self) -> u64 {
        self.held.len() as u64
    }

    /// Sends of an episode after its first.
    pub fn resent(&self) -> u64 {
        self.resent
    }

    /// The unacknowledged numbers as ranges, e.g. `3-7, 12` (for the log).
    pub fn missing(&self) -> String {
        let mut ranges: Vec<(u64, u64)> = Vec::new();
        for u in &self.held {
            match ranges.last_mut() {
                Some((_, end)) if *end + 1 == u.seq => *end = u.seq,
                _ => ranges.push((u.seq, u.seq)),
            }
        }
        ranges
            .iter()
            .map(|&(a, b)| {
                if a == b {
                    a.to_string()
                } else {
                    format!("{a}-{b}")
                }
            })
            .collect::<Vec<_>>()
            .join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tap_proto::fixtures;

    fn outbox_with(n: u64) -> (Outbox, Instant) {
        let mut out = Outbox::new(9);
        let t0 = Instant::now();
        for _ in 0..n {
            let mut e = fixtures::episode("a", 100, 4);
            out.send(&mut e, t0, 1);
        }
        (out, t0)
    }

    #[test]
    fn episodes_are_numbered_in_send_order_and_carry_the_incarnation() {
        let mut out = Outbox::new(9);
        let mut e = fixtures::episode("a", 100, 4);
        let frame = out.send(&mut e, Instant::now(), 1);
        assert_eq!((e.episode_id, e.incarnation), (0, 9));
        let back: Episode = tap_proto::decode(&frame.to_bytes(), usize::MAX).unwrap();
        assert_eq!(back, e);
        out.send(&mut e, Instant::now(), 1);
        assert_eq!(e.episode_id, 1);
        assert_eq!((out.sent(), out.delivered()), (2, 0));
    }

    #[test]
    fn acknowledgements_drop_the_prefix_and_the_listed_numbers_beyond_it() {
        let (mut out, _) = outbox_with(8);
        let ack = AckReply {
            received: 2,
            beyond: vec![4, 5, 7],
        };
        assert_eq!(out.acknowledge(&ack), 5);
        assert_eq!(out.missing(), "2-3, 6");
        assert_eq!((out.delivered(), out.unacknowledged()), (5, 3));
        assert_eq!(
            out.acknowledge(&AckReply {
                received: 8,
                beyond: vec![]
            }),
            3
        );
        assert!(out.is_empty());
        assert_eq!(out.delivered(), 8);
    }

    #[test]
    fn a_gap_goes_again_soon_and_the_tail_only_late_or_to_a_new_replay() {
        let (mut out, t0) = outbox_with(4);
        out.acknowledge(&AckReply {
            received: 1,
            beyond: vec![2],
        });
        assert_eq!(out.missing(), "1, 3");
        assert!(out.due(t0, 1).is_empty(), "just sent");
        let gap = t0 + RESEND_GAP_AFTER;
        assert_eq!(out.due(gap, 1).len(), 1, "1 is lost: 2 got through");
        assert!(out.due(gap, 1).is_empty(), "a resend restarts the wait");
        assert_eq!(out.due(gap, 2).len(), 1, "3 to a new replay at once");
        assert!(out.due(gap, 2).is_empty(), "and once");
        let tail = gap + RESEND_TAIL_AFTER;
        assert_eq!(out.due(tail, 2).len(), 2, "both, long unacknowledged");
        assert_eq!(out.resent(), 4);
    }

    #[test]
    fn a_full_outbox_takes_nothing_new() {
        let (out, _) = outbox_with(MAX_HELD as u64);
        assert!(out.is_full());
        let (out, _) = outbox_with(MAX_HELD as u64 - 1);
        assert!(!out.is_full());
        assert!(!Outbox::new(1).is_full());
    }
}
