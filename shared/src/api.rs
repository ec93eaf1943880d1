//! The coordinator's gRPC API, generated from `shared/proto/hdmi.proto` (package `hdmi.v1`).

#![allow(missing_docs, clippy::all)]

tonic::include_proto!("hdmi.v1");

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("hdmi_descriptor");

/// The states' names as the CLI, `hdmi top`, the dashboard and the JSON views show them:
/// `name()` of a state, `name_of(n)` of a proto number (`unknown` for one this build does not
/// know, or an unset state).
macro_rules! state_names {
    ($($state:ident { $($variant:ident => $name:literal),* $(,)? })*) => {$(
        impl $state {
            /// The state's lower-case name.
            pub fn name(self) -> &'static str {
                match self {
                    Self::Unspecified => "unknown",
                    $(Self::$variant => $name,)*
                }
            }

            /// The name of the state numbered `n` in the proto.
            pub fn name_of(n: i32) -> &'static str {
                Self::try_from(n).map_or("unknown", Self::name)
            }
        }
    )*};
}

state_names! {
    TaskState {
        Waiting => "waiting",
        Ready => "ready",
        Running => "running",
        Done => "done",
        Failed => "failed",
        Cancelled => "cancelled",
    }
    JobState { Running => "running", Done => "done", Failed => "failed", Cancelled => "cancelled" }
    SweepState { Running => "running", Done => "done", Failed => "failed", Cancelled => "cancelled" }
    TrialState {
        Running => "running",
        Done => "done",
        Failed => "failed",
        Stopped => "stopped",
        Cancelled => "cancelled",
    }
}
