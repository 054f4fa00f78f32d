//! What a client follows: its channel subscriptions and the parameters
//! it asked to be told of.

use std::collections::BTreeSet;

use axum::extract::ws::Message;

use super::protocol::{self, ERROR, WARNING};
use super::{channel_id, status};
use crate::channels::live::Live;
use crate::channels::{Channel, TOPICS};

/// Which parameters a client follows.
#[derive(Default)]
pub(super) struct ParameterSubscriptions {
    all: bool,
    names: BTreeSet<String>,
}

impl ParameterSubscriptions {
    pub(super) fn change(&mut self, subscribe: bool, names: Vec<String>) {
        match (subscribe, names.is_empty()) {
            (true, true) => self.all = true,
            (true, false) => self.names.extend(names),
            (false, true) => {
                self.all = false;
                self.names.clear();
            }
            (false, false) => {
                for n in names {
                    self.names.remove(&n);
                }
            }
        }
    }

    pub(super) fn follows(&self, name: &str) -> bool {
        self.all || self.names.contains(name)
    }
}

/// The writer's view of the client's subscriptions: per channel, the
/// client's subscription id.
#[derive(Default)]
pub(super) struct Subscriptions {
    pub(super) by_channel: [Option<u32>; TOPICS.len()],
}

impl Subscriptions {
    pub(super) fn subscribe(&mut self, list: Vec<protocol::Subscription>, enc: &mut Live) -> Vec<Message> {
        let mut problems = Vec::new();
        for s in list {
            let Some(c) = Channel::ALL.into_iter().find(|&c| channel_id(c) == s.channel_id) else {
                problems.push(status(
                    ERROR,
                    format!("subscribe: no channel {} (the channels are 1 to {})", s.channel_id, TOPICS.len()),
                ));
                continue;
            };
            if self.by_channel.contains(&Some(s.id)) {
                problems.push(status(ERROR, format!("subscribe: subscription id {} is already in use", s.id)));
                continue;
            }
            if let Some(other) = self.by_channel[c as usize] {
                problems.push(status(
                    ERROR,
                    format!("subscribe: {} is already subscribed, as subscription {other}", c.topic()),
                ));
                continue;
            }
            self.by_channel[c as usize] = Some(s.id);
            if c == Channel::Scene {
                enc.redraw();
            }
        }
        self.apply(enc);
        problems
    }

    pub(super) fn unsubscribe(&mut self, ids: Vec<u32>, enc: &mut Live) -> Vec<Message> {
        let mut problems = Vec::new();
        for id in ids {
            match self.by_channel.iter_mut().find(|s| **s == Some(id)) {
                Some(s) => *s = None,
                None => problems.push(status(WARNING, format!("unsubscribe: no subscription {id}"))),
            }
        }
        self.apply(enc);
        problems
    }

    pub(super) fn apply(&self, enc: &mut Live) {
        for (w, s) in enc.wanted.iter_mut().zip(&self.by_channel) {
            *w = s.is_some();
        }
    }

    pub(super) fn any(&self) -> bool {
        self.by_channel.iter().any(Option::is_some)
    }
}
