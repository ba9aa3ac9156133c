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

use std::collections::VecDeque;
use std::time::{Duration, Instant};
use tap_proto::{encode, AckReply, Episode};
use zenoh::bytes::ZBytes;

/// How often an actor with unacknowledged episodes asks the replay what it has.
pub const ACK_EVERY: Duration = Duration::from_millis(250);

/// An episode unacknowledged this long after it was sent is sent again. A replay serves an
/// acknowledgement within milliseconds of storing an episode; this much later, the episode was
/// lost on the way or the replay restarted without it.
pub const RESEND_AFTER: Duration = Duration::from_secs(3);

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
}

/// The episodes an actor process has sent and the replay has not acknowledged yet.
pub struct Outbox {
    incarnation: u64,
    next_seq: u64,
    held: VecDeque<Unacked>,
    held_bytes: usize,
    resent: u64,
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
        }
    }

    /// This process's incarnation.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Numbers `episode` as the next one sent and encodes it: the frame to put, kept (a cheap
    /// reference to the same bytes) until acknowledged.
    pub fn send(&mut self, episode: &mut Episode, now: Instant) -> ZBytes {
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
        });
        self.held_bytes += bytes;
        self.next_seq += 1;
        frame
    }

    /// Drops what `ack` says the replay has; returns how many episodes that acknowledged.
    pub fn acknowledge(&mut self, ack: &AckReply) -> u64 {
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

    /// The frames sent `after` ago or longer and still unacknowledged, marked as sent now.
    pub fn due(&mut self, now: Instant, after: Duration) -> Vec<ZBytes> {
        let mut frames = Vec::new();
        for u in &mut self.held {
            if now.saturating_duration_since(u.sent_at) >= after {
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
            out.send(&mut e, t0);
        }
        (out, t0)
    }

    #[test]
    fn episodes_are_numbered_in_send_order_and_carry_the_incarnation() {
        let mut out = Outbox::new(9);
        let mut e = fixtures::episode("a", 100, 4);
        let frame = out.send(&mut e, Instant::now());
        assert_eq!((e.episode_id, e.incarnation), (0, 9));
        let back: Episode = tap_proto::decode(&frame.to_bytes(), usize::MAX).unwrap();
        assert_eq!(back, e);
        out.send(&mut e, Instant::now());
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
    fn only_episodes_unacknowledged_for_the_resend_interval_are_due() {
        let (mut out, t0) = outbox_with(3);
        assert!(out
            .due(t0 + Duration::from_secs(1), RESEND_AFTER)
            .is_empty());
        let later = t0 + RESEND_AFTER;
        assert_eq!(out.due(later, RESEND_AFTER).len(), 3);
        assert!(
            out.due(later + Duration::from_secs(1), RESEND_AFTER)
                .is_empty(),
            "a resend restarts the interval"
        );
        assert_eq!(out.resent(), 3);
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
