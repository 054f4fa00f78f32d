//! A session rebuilt from its log: its spec run through the core with
//! its commands, each at the tick the session took it, up to the tick it
//! had reached. The core is deterministic, so the world at that tick is
//! the one the lost node had, to the bit; a recording's replay
//! (`sinks::recorder::replay`) applies the commands the same way.

use async_nats::jetstream;
use futures_util::StreamExt;
use serde_json::Value;

use formation_core::World;

use super::journal::{subject, COMMAND_KINDS, END_KINDS, SEEK_KIND};
use super::SPEC_SUBJECT;
use crate::session::Pacing;
use crate::wire::{SessionPatch, SessionSpec};

/// Why a session could not be rebuilt from its log, or taken by a node.
#[derive(Debug, thiserror::Error)]
pub enum RestoreError {
    /// The log could not be read (NATS, or a message that is not ours).
    #[error("{0}")]
    Log(String),
    /// The log says the session ended: there is nothing to restore.
    #[error("it had ended")]
    Ended,
    /// The spec or a command would not run again.
    #[error("{0}")]
    Replay(String),
    /// The node would not start it (its limits, or shutting down).
    #[error("{0}")]
    Start(#[from] crate::registry::RegistryError),
    /// A node asked to take a session is leaving too.
    #[error("node {0} is leaving too")]
    Leaving(String),
    /// The session directory has no such session.
    #[error("no such session")]
    NoSuchSession,
    /// The directory names another node than the one that asks.
    #[error("session {id} runs on {owner}, not {asker}")]
    NotTheirs { id: u64, owner: String, asker: String },
    /// It is being restored here already.
    #[error("already being restored")]
    AlreadyMoving,
    /// Another node claimed it first.
    #[error("another node took it first")]
    TakenFirst,
}

fn log(message: String) -> RestoreError {
    RestoreError::Log(message)
}

/// The header of a fork's spec in the log: where the fork started.
pub const FORK_HEADER: &str = "Formation-Fork";

/// How a fork began, as the header of its spec says. Its log starts with
/// a copy of the parent's commands up to the tick, so that it is rebuilt
/// without the parent (which may be gone by then).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ForkStart {
    pub parent: u64,
    pub tick: u64,
    /// How many of the fork's first entries are the parent's.
    pub prefix: usize,
    /// The world's count of obstacle changes when the fork began.
    pub obstacle_changes: u64,
}

/// A session's log as JetStream holds it.
#[derive(Debug, Clone)]
pub struct Logged {
    pub spec: SessionSpec,
    /// `(seq, tick, event)`, in order.
    pub entries: Vec<(u64, u64, Value)>,
    /// Set when the session is a fork.
    pub fork: Option<ForkStart>,
}

/// A log with its seeks carried out: the commands the session's present
/// comes from, in order, and what the seeks did.
pub struct Effective<'a> {
    /// `(tick, event)`, ticks ascending.
    pub commands: Vec<(u64, &'a Value)>,
    /// The tick the last seek went back to.
    pub last_seek: Option<u64>,
    pub seeks: u64,
    /// Obstacle commands a seek undid.
    pub undone_obstacle_changes: u64,
}

impl Logged {
    /// Whether the log says the session ended (it is not restored).
    pub fn ended(&self) -> bool {
        self.entries.iter().any(|(_, _, e)| END_KINDS.contains(&e["kind"].as_str().unwrap_or("")))
    }

    /// The number the next entry gets.
    pub fn next_seq(&self) -> u64 {
        self.entries.last().map_or(1, |(seq, _, _)| seq + 1)
    }

    /// The least tick the session reached, as its commands show: a
    /// command logged at tick `t` was taken when it was at `t - 1`, an
    /// advance is logged at the tick it ended on, and a seek went back to
    /// its tick.
    pub fn reached(&self) -> u64 {
        let e = self.effective();
        let at = |(t, event): &(u64, &Value)| if event["kind"] == "advanced" { *t } else { t.saturating_sub(1) };
        let commands = e.commands.iter().map(at).max().unwrap_or(0);
        commands.max(e.last_seek.unwrap_or(0))
    }

    /// The commands a seek (`seeked`, logged like a command) left: each
    /// seek to `T` undoes those that took effect after `T`, as the
    /// session's own history did.
    pub fn effective(&self) -> Effective<'_> {
        let mut e = Effective { commands: Vec::new(), last_seek: None, seeks: 0, undone_obstacle_changes: 0 };
        for (_, tick, event) in &self.entries {
            if event["kind"] != SEEK_KIND {
                e.commands.push((*tick, event));
                continue;
            }
            let to = event["to_tick"].as_u64().unwrap_or(0);
            while e.commands.last().is_some_and(|(t, _)| *t > to) {
                let (_, undone) = e.commands.pop().expect("just seen");
                if undone["kind"].as_str().is_some_and(|k| k.starts_with("obstacle_")) {
                    e.undone_obstacle_changes += 1;
                }
            }
            e.last_seek = Some(to);
            e.seeks += 1;
        }
        e
    }
}

/// Reads session `id`'s spec and log.
pub async fn read(stream: &jetstream::stream::Stream, id: u64) -> Result<Logged, RestoreError> {
    let spec_msg = stream.direct_get(id).await.map_err(|e| log(format!("the spec of session {id}: {e}")))?;
    if spec_msg.subject.as_str() != SPEC_SUBJECT {
        return Err(log(format!("message {id} of the log is not a session's spec")));
    }
    let spec: SessionSpec =
        serde_json::from_slice(&spec_msg.payload).map_err(|e| log(format!("the spec of session {id}: {e}")))?;
    let fork = match spec_msg.headers.get(FORK_HEADER) {
        Some(v) => Some(
            serde_json::from_str::<ForkStart>(v.as_ref())
                .map_err(|e| log(format!("the fork header of session {id}: {e}")))?,
        ),
        None => None,
    };
    let subject = subject(id);
    let last = match stream.direct_get_last_for_subject(&subject).await {
        Ok(m) => m.sequence,
        // No commands.
        Err(_) => return Ok(Logged { spec, entries: Vec::new(), fork }),
    };
    let consumer = stream
        .create_consumer(jetstream::consumer::pull::OrderedConfig {
            filter_subject: subject.clone(),
            ..Default::default()
        })
        .await
        .map_err(|e| log(format!("reading the log of session {id}: {e}")))?;
    let mut messages = consumer.messages().await.map_err(|e| log(format!("reading the log of session {id}: {e}")))?;
    let mut entries = Vec::new();
    while let Some(m) = tokio::time::timeout(std::time::Duration::from_secs(10), messages.next())
        .await
        .map_err(|_| log(format!("the log of session {id} stopped coming")))?
    {
        let m = m.map_err(|e| log(format!("reading the log of session {id}: {e}")))?;
        let seq_in_stream = m.info().map_err(|e| log(e.to_string()))?.stream_sequence;
        let v: Value =
            serde_json::from_slice(&m.payload).map_err(|e| log(format!("an entry of session {id}'s log: {e}")))?;
        let (Some(seq), Some(tick)) = (v["seq"].as_u64(), v["tick"].as_u64()) else {
            return Err(log(format!("an entry of session {id}'s log without its seq or tick")));
        };
        entries.push((seq, tick, v["event"].clone()));
        if seq_in_stream >= last {
            break;
        }
    }
    Ok(Logged { spec, entries, fork })
}

/// What a rebuilt session starts from.
pub struct Rebuilt {
    pub world: World,
    pub pacing: Pacing,
    pub name: Option<String>,
    pub command_seq: u64,
    pub origin: Option<crate::wire::ForkOrigin>,
}

/// Runs the log up to tick `target` (CPU work; call it off the runtime),
/// with the replay recordings are checked with.
pub fn rebuild(logged: &Logged, target: u64) -> Result<Rebuilt, RestoreError> {
    use crate::sinks::recorder::replay;
    let (mut world, mut rate) = replay::start(&logged.spec).map_err(|e| RestoreError::Replay(e.to_string()))?;
    let first_changes = world.obstacles().changes();
    let effective = logged.effective();
    // Every entry is at most one tick past the target (see `reached`).
    let mut commands = effective.commands.iter().copied().peekable();
    replay::step_through(&mut world, &mut rate, &mut commands, target, |_, _, _| Ok(()))
        .map_err(|e| RestoreError::Replay(e.to_string()))?;
    // Commands taken while it stood at the target (paused, or just before
    // the last mark).
    for (tick, e) in commands.take_while(|(t, _)| *t <= target + 1) {
        replay::apply(&mut world, &mut rate, e)
            .map_err(|m| RestoreError::Replay(format!("the command at tick {tick}: {m}")))?;
    }
    let counted = obstacle_changes(logged, &effective, first_changes, world.obstacles().changes());
    if counted > world.obstacles().changes() {
        world.renumber_obstacle_changes(counted - 1);
    }
    let (pacing, name, command_seq) = standing(logged, rate)?;
    let origin = logged.fork.map(|f| crate::wire::ForkOrigin { parent: f.parent, tick: f.tick });
    Ok(Rebuilt { world, pacing, name, command_seq, origin })
}

/// The count of obstacle changes the session's world had: what the
/// commands left made, and one for each undone command and each seek (a
/// seek counts on from the later world's count), from the count a fork
/// began with. Nothing a step computes depends on it; readers tell
/// obstacle sets apart by it.
fn obstacle_changes(logged: &Logged, e: &Effective, first: u64, replayed: u64) -> u64 {
    let mut counted = replayed + e.undone_obstacle_changes + e.seeks;
    if let Some(f) = logged.fork {
        let copied = logged.entries[..f.prefix.min(logged.entries.len())]
            .iter()
            .filter(|(_, _, e)| e["kind"].as_str().is_some_and(|k| k.starts_with("obstacle_")))
            .count() as u64;
        counted = (counted + f.obstacle_changes).saturating_sub(first + copied);
    }
    counted
}

/// What the session was, beside its world: its pacing and name from its
/// settings, and how many commands it took (an update logs its settings,
/// then paused or resumed: one command). A seek leaves the pacing as it
/// was; a fork's copy of its parent's commands counts for none of these.
fn standing(logged: &Logged, rate: f64) -> Result<(Pacing, Option<String>, u64), RestoreError> {
    let spec = &logged.spec;
    let mut pacing = Pacing {
        rate_hz: rate,
        real_time_factor: spec.real_time_factor.unwrap_or(1.0),
        unthrottled: spec.unthrottled.unwrap_or(false),
        // A fork starts paused until its changes are in.
        paused: logged.fork.is_some() || spec.paused.unwrap_or(false),
    };
    let mut name = spec.name.clone();
    let mut command_seq = 0;
    let own = logged.fork.map_or(0, |f| f.prefix);
    for (_, tick, e) in logged.entries.iter().skip(own) {
        let kind = e["kind"].as_str().unwrap_or("");
        if COMMAND_KINDS.contains(&kind) && !matches!(kind, "paused" | "resumed") {
            command_seq += 1;
        }
        if kind == "settings" {
            let patch: SessionPatch = serde_json::from_value(e["patch"].clone())
                .map_err(|m| RestoreError::Replay(format!("the settings at tick {tick}: {m}")))?;
            pacing.real_time_factor = patch.real_time_factor.unwrap_or(pacing.real_time_factor);
            pacing.unthrottled = patch.unthrottled.unwrap_or(pacing.unthrottled);
            pacing.paused = patch.paused.unwrap_or(pacing.paused);
            if let Some(n) = patch.name {
                name = Some(n);
            }
        }
    }
    Ok((pacing, name, command_seq))
}
