//! `tracing` to stderr and to /rosout: a layer that forwards this crate's events to the
//! node's rosout publisher once the node exists.

use std::fmt::Write as _;
use std::sync::{Mutex, OnceLock};

use ros2_client::builtin_interfaces::Time;
use ros2_client::log::LogLevel;
use ros2_client::rosout::{NodeLoggingHandle, RosoutRaw};
use tracing::field::{Field, Visit};
use tracing::Metadata;
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::filter::{EnvFilter, FilterExt, LevelFilter};
use tracing_subscriber::layer::{Context, Filter, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{Layer, Registry};

static ROSOUT: OnceLock<Mutex<NodeLoggingHandle>> = OnceLock::new();

/// From now on, this crate's log events also go to /rosout.
pub fn attach_rosout(handle: NodeLoggingHandle) {
    if ROSOUT.set(Mutex::new(handle)).is_err() {
        tracing::warn!("rosout is already attached");
    }
}

#[derive(Default)]
struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        let sep = if self.0.is_empty() { "" } else { " " };
        if field.name() == "message" {
            let _ = write!(self.0, "{sep}{value:?}");
        } else {
            let _ = write!(self.0, "{sep}{}={value:?}", field.name());
        }
    }
}

struct RosoutLayer;

impl<S: Subscriber> Layer<S> for RosoutLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        // ros2-client logs while it publishes to rosout: only our own events go there.
        if !meta.target().starts_with("gated_vla") {
            return;
        }
        let Some(handle) = ROSOUT.get() else {
            return;
        };
        let level = match *meta.level() {
            Level::ERROR => LogLevel::Error,
            Level::WARN => LogLevel::Warn,
            Level::INFO => LogLevel::Info,
            _ => LogLevel::Debug,
        };
        let mut message = Message::default();
        event.record(&mut message);
        let Ok(handle) = handle.lock() else {
            return;
        };
        handle.rosout_raw(
            Time::now(),
            level,
            handle.base_name(),
            &message.0,
            meta.file().unwrap_or(""),
            meta.module_path().unwrap_or(""),
            meta.line().unwrap_or(0),
        );
    }
}

/// Drops the one error RustDDS logs for the node's own two readers of /clock: ours as
/// rosgraph_msgs/Clock, which ROS publishers match, and ros2-client's spinner's as
/// builtin_interfaces/Time (the same bytes, a type name no ROS publisher matches). Nothing a
/// user can act on; any other inconsistent topic still shows.
struct OwnClockReaders;

impl<S> Filter<S> for OwnClockReaders {
    fn enabled(&self, _meta: &Metadata<'_>, _cx: &Context<'_, S>) -> bool {
        true
    }

    fn event_enabled(&self, event: &Event<'_>, _cx: &Context<'_, S>) -> bool {
        // RustDDS logs through `log`: bridged events carry the target "log", so the text
        // alone, specific as it is, tells this one apart.
        if *event.metadata().level() != Level::ERROR {
            return true;
        }
        let mut message = Message::default();
        event.record(&mut message);
        let m = &message.0;
        !(m.contains("Inconsistent topic update")
            && m.contains("rosgraph_msgs::msg::dds_::Clock_")
            && m.contains("builtin_interfaces::msg::dds_::Time_"))
    }
}

/// Drops ros2-client's echo of what it publishes on /rosout (`[rosout] (node) ...`): our
/// events reach stderr themselves, so each line would show twice.
struct RosoutEcho;

impl<S> Filter<S> for RosoutEcho {
    fn enabled(&self, _meta: &Metadata<'_>, _cx: &Context<'_, S>) -> bool {
        true
    }

    fn event_enabled(&self, event: &Event<'_>, _cx: &Context<'_, S>) -> bool {
        if !event.metadata().target().starts_with("ros2_client::rosout") {
            return true;
        }
        let mut message = Message::default();
        event.record(&mut message);
        !message.0.starts_with("[rosout]")
    }
}

/// ros2-client warns at every start when `ROS_DISTRO` is unset (a node started by hand, with
/// no ROS environment sourced). The wire types are the build's, whatever the variable says:
/// set it to them; the node says so once (`announce`), a client tool beside it need not.
pub fn settle_ros_distro(announce: bool) {
    let built = ros2_client::COMPILED_ROS_DISTRO.as_str();
    if std::env::var_os("ROS_DISTRO").is_none() {
        // Before any other thread exists: main calls this first.
        std::env::set_var("ROS_DISTRO", built);
        if announce {
            tracing::info!(
                "ROS_DISTRO is not set: speaking {built}'s wire types, as this build does"
            );
        }
    }
}

/// stderr with `RUST_LOG` (or `--log-level`) filtering, plus /rosout at info and above.
pub fn init(log_level: Option<&str>) {
    // ros2-client's own service clients send no related_sample_identity, and its server warns
    // on every such request before using the request's own identity, which is right: nothing
    // for a user to act on.
    let default = format!(
        "{},ros2_client=warn,ros2_client::service::wrappers=error,rustdds=error",
        log_level.unwrap_or("info")
    );
    let filter = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| EnvFilter::try_new(v).ok())
        .unwrap_or_else(|| EnvFilter::new(default));
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(colour_stderr())
        .with_filter(filter.and(OwnClockReaders).and(RosoutEcho));
    let rosout = RosoutLayer.with_filter(LevelFilter::INFO);
    Registry::default().with(stderr).with(rosout).init();
}

/// ANSI colours only for a person at a terminal: none in a log file or a pipe, none under
/// NO_COLOR (no-color.org: set and not empty).
pub fn colour_stderr() -> bool {
    let no_color = std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty());
    std::io::IsTerminal::is_terminal(&std::io::stderr()) && !no_color
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    use super::*;

    struct Count(Arc<AtomicUsize>);

    impl<S: Subscriber> Layer<S> for Count {
        fn on_event(&self, _event: &Event<'_>, _ctx: Context<'_, S>) {
            self.0.fetch_add(1, Ordering::SeqCst);
        }
    }

    #[test]
    fn only_the_nodes_own_clock_readers_are_left_unsaid() {
        let seen = Arc::new(AtomicUsize::new(0));
        let subscriber =
            Registry::default().with(Count(Arc::clone(&seen)).with_filter(OwnClockReaders));
        tracing::subscriber::with_default(subscriber, || {
            tracing::error!(
                target: "rustdds::discovery::discovery_db",
                "Inconsistent topic update from {}: type was: {:?} new type: {:?}",
                "us",
                "rosgraph_msgs::msg::dds_::Clock_",
                "builtin_interfaces::msg::dds_::Time_"
            );
            tracing::error!(
                target: "rustdds::discovery::discovery_db",
                "Inconsistent topic update from {}: type was: {:?} new type: {:?}",
                "us",
                "std_msgs::msg::dds_::String_",
                "sensor_msgs::msg::dds_::Image_"
            );
            tracing::info!("ours");
        });
        assert_eq!(seen.load(Ordering::SeqCst), 2);
    }

    #[test]
    fn rosouts_echo_of_our_lines_is_dropped_its_own_warnings_are_not() {
        let seen = Arc::new(AtomicUsize::new(0));
        let subscriber = Registry::default().with(Count(Arc::clone(&seen)).with_filter(RosoutEcho));
        tracing::subscriber::with_default(subscriber, || {
            tracing::warn!(target: "ros2_client::rosout", "[rosout] (gated_vla_node) frame rejected");
            tracing::warn!(target: "ros2_client::rosout", "Failed to publish message to `rosout`!");
            tracing::warn!("frame rejected");
        });
        assert_eq!(seen.load(Ordering::SeqCst), 2);
    }
}
