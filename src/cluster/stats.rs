//! What a node counts of the cluster, for `/metrics`.

use std::fmt::Write;

use crate::telemetry::Counter;

/// Why a message on the cluster's subjects was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejected {
    /// Not a frame or a record of ours: a subject or payload we do not
    /// write.
    Malformed,
    /// A pipe frame for a pipe that is not open here.
    UnknownPipe,
    /// A pipe frame out of order, over the window, or after the end.
    PipeProtocol,
    /// A node record that does not name its own key, or a session
    /// record that is not ours.
    Foreign,
    /// Asked of a node with no room to take it.
    Overloaded,
}

impl Rejected {
    const ALL: [Rejected; 5] =
        [Rejected::Malformed, Rejected::UnknownPipe, Rejected::PipeProtocol, Rejected::Foreign, Rejected::Overloaded];

    fn label(self) -> &'static str {
        match self {
            Rejected::Malformed => "malformed",
            Rejected::UnknownPipe => "unknown_pipe",
            Rejected::PipeProtocol => "pipe_protocol",
            Rejected::Foreign => "foreign",
            Rejected::Overloaded => "overloaded",
        }
    }
}

#[derive(Debug, Default)]
pub struct ClusterStats {
    rejected: [Counter; 5],
    pub pipes_opened: Counter,
    pub pipes_accepted: Counter,
    pub pipes_timed_out: Counter,
    pub pipe_bytes_out: Counter,
    /// Requests this node sent on to the node that owns their session.
    pub forwarded: Counter,
    /// Forwarded requests whose owner did not answer.
    pub forward_failures: Counter,
    pub heartbeats_failed: Counter,
    /// Sessions of lost nodes restored here.
    pub restored: Counter,
    /// Sessions of lost nodes that could not be restored.
    pub restore_failures: Counter,
    /// Sessions this node handed to another as it stopped.
    pub handed_over: Counter,
    pub nats_reconnects: Counter,
}

impl ClusterStats {
    pub fn reject(&self, why: Rejected) {
        self.rejected[why as usize].inc();
        tracing::debug!(reason = why.label(), "rejected a message on the cluster's subjects");
    }

    pub fn rejected(&self, why: Rejected) -> u64 {
        self.rejected[why as usize].get()
    }

    pub fn render(&self, out: &mut String, nodes: usize, pipes: usize) {
        let _ = writeln!(
            out,
            "# HELP formation_cluster_rejected_messages_total Messages on the cluster's subjects this node did not take, by reason.\n# TYPE formation_cluster_rejected_messages_total counter"
        );
        for r in Rejected::ALL {
            let _ = writeln!(
                out,
                "formation_cluster_rejected_messages_total{{reason=\"{}\"}} {}",
                r.label(),
                self.rejected(r)
            );
        }
        for (name, help, c) in [
            (
                "formation_cluster_pipes_opened_total",
                "Pipes this node opened to owners of sessions.",
                &self.pipes_opened,
            ),
            ("formation_cluster_pipes_accepted_total", "Pipes other nodes opened to this one.", &self.pipes_accepted),
            (
                "formation_cluster_pipes_timed_out_total",
                "Pipes reset because their far end fell silent.",
                &self.pipes_timed_out,
            ),
            ("formation_cluster_pipe_bytes_sent_total", "Bytes this node sent through pipes.", &self.pipe_bytes_out),
            (
                "formation_cluster_forwarded_requests_total",
                "Requests sent on to the node that owns their session.",
                &self.forwarded,
            ),
            (
                "formation_cluster_forward_failures_total",
                "Forwarded requests whose node did not answer.",
                &self.forward_failures,
            ),
            (
                "formation_cluster_heartbeats_failed_total",
                "Heartbeats that could not be written.",
                &self.heartbeats_failed,
            ),
            (
                "formation_cluster_sessions_restored_total",
                "Sessions of lost nodes, or handed over, restored here from their logs.",
                &self.restored,
            ),
            (
                "formation_cluster_restore_failures_total",
                "Sessions of lost nodes that could not be restored.",
                &self.restore_failures,
            ),
            (
                "formation_cluster_sessions_handed_over_total",
                "Sessions this node handed to another as it stopped.",
                &self.handed_over,
            ),
            ("formation_cluster_nats_reconnects_total", "Times the NATS connection came back.", &self.nats_reconnects),
        ] {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}", c.get());
        }
        let _ = writeln!(out, "# HELP formation_cluster_nodes Live nodes this node sees, itself included.\n# TYPE formation_cluster_nodes gauge\nformation_cluster_nodes {nodes}");
        let _ = writeln!(out, "# HELP formation_cluster_pipes Pipes open now.\n# TYPE formation_cluster_pipes gauge\nformation_cluster_pipes {pipes}");
    }
}
