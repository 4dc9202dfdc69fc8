//! How the node makes its DDS entities, each with the QoS of what it is for: publishers,
//! subscriptions, service servers, the action server and the action client, named under the
//! node's rules ([`Names`]), and the loop that answers a service's requests. Every QoS
//! profile the node uses is made here.

use anyhow::{anyhow, Result};
use futures::{pin_mut, StreamExt};
use ros2_client::action::{
    ActionClient, ActionClientQosPolicies, ActionServer, ActionServerQosPolicies,
};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    ActionTypeName, Message, MessageTypeName, Name, Node, Publisher, QosProfile, Server,
    ServiceMapping, ServiceTypeName, Subscription,
};

use super::args::Names;
use crate::ros::publisher_qos;

/// A subscription's reliability, as the QoS parameters name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    BestEffort,
    Reliable,
}

/// A subscription's QoS: `reliability`, keep last `depth`, transient local or volatile.
pub fn subscription_qos(
    reliability: Reliability,
    depth: usize,
    transient_local: bool,
) -> QosProfile {
    let qos = QosProfile::subscription_default().history(History::KeepLast { depth });
    let qos = match reliability {
        Reliability::BestEffort => qos.reliability_best_effort(),
        Reliability::Reliable => qos.reliability_reliable(WhenFull::DEFAULT),
    };
    qos.durability(if transient_local {
        Durability::TransientLocal
    } else {
        Durability::Volatile
    })
}

/// A service's requests and responses: rclcpp's services default
/// (`rmw_qos_profile_services_default`): reliable, keep last 10, volatile.
pub fn service_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// The rcl_interfaces parameter services': reliable, keep last 1, volatile, as ros2-client
/// serves its own (node.rs, `spinner`), which [`param_services`](super::param_services)
/// replaced one for one.
pub fn parameter_service_qos() -> QosProfile {
    service_qos().history(History::KeepLast { depth: 1 })
}

/// rcl's action server defaults: the goal, result and cancel services as services, the
/// feedback as a default publisher (reliable, keep last 10, volatile) and the status
/// reliable, transient local, keep last 1 (`rcl_action_qos_profile_status_default`): a
/// client subscribes so and counts the server available only once it has matched it.
pub fn action_server_qos() -> ActionServerQosPolicies {
    ActionServerQosPolicies {
        goal_service: service_qos(),
        result_service: service_qos(),
        cancel_service: service_qos(),
        feedback_publisher: publisher_qos(),
        status_publisher: service_qos()
            .durability(Durability::TransientLocal)
            .history(History::KeepLast { depth: 1 }),
    }
}

/// The action client's: the services as services, the feedback and status subscriptions
/// reliable, keep last 10, volatile (a volatile subscription matches rcl's transient-local
/// status publisher too).
pub fn action_client_qos() -> ActionClientQosPolicies {
    ActionClientQosPolicies {
        goal_service: service_qos(),
        result_service: service_qos(),
        cancel_service: service_qos(),
        feedback_subscription: publisher_qos(),
        status_subscription: publisher_qos(),
    }
}

fn ros_name(names: &Names, name: &str) -> Result<Name> {
    let resolved = names.resolve(name);
    Name::parse(&resolved).map_err(|e| anyhow!("bad name {resolved:?} (from {name:?}): {e:?}"))
}

/// Creates the DDS entities of one node under its name rules.
pub struct Wiring<'a> {
    pub node: &'a mut Node,
    pub names: &'a Names,
}

impl Wiring<'_> {
    /// `name` as the node's rules resolve it.
    pub fn name(&self, name: &str) -> Result<Name> {
        ros_name(self.names, name)
    }

    pub fn subscribe<M: 'static>(
        &mut self,
        name: &str,
        (pkg, ty): (&str, &str),
        qos: &QosProfile,
    ) -> Result<Subscription<M>> {
        let ros = self.name(name)?;
        let topic = self
            .node
            .create_topic(&ros, MessageTypeName::new(pkg, ty), qos)
            .map_err(|e| anyhow!("cannot create topic {ros}: {e:?}"))?;
        self.node
            .create_subscription::<M>(&topic, Some(qos.clone()))
            .map_err(|e| anyhow!("cannot subscribe to {ros}: {e:?}"))
    }

    /// A publisher with [`publisher_qos`].
    pub fn advertise<M: serde::Serialize>(
        &mut self,
        name: &str,
        (pkg, ty): (&str, &str),
    ) -> Result<Publisher<M>> {
        let ros = self.name(name)?;
        let qos = publisher_qos();
        let topic = self
            .node
            .create_topic(&ros, MessageTypeName::new(pkg, ty), &qos)
            .map_err(|e| anyhow!("cannot create topic {ros}: {e:?}"))?;
        self.node
            .create_publisher::<M>(&topic, None)
            .map_err(|e| anyhow!("cannot publish on {ros}: {e:?}"))
    }

    /// A service server on `name`, with [`service_qos`].
    pub fn service<Req, Resp>(&mut self, name: &str, ty: (&str, &str)) -> Result<Server<Req, Resp>>
    where
        Req: Message + Clone + 'static,
        Resp: Message + 'static,
    {
        let ros = self.name(name)?;
        self.server(&ros, name, ty, service_qos())
    }

    /// The rcl_interfaces parameter service `<fqn>/<service>` (by the node's name, not
    /// remapped), with [`parameter_service_qos`].
    pub fn parameter_service<Req, Resp>(
        &mut self,
        fqn: &str,
        service: &str,
        ty: &str,
    ) -> Result<Server<Req, Resp>>
    where
        Req: Message + Clone + 'static,
        Resp: Message + 'static,
    {
        let name = Name::new(fqn, service)
            .map_err(|e| anyhow!("bad service name {fqn}/{service}: {e:?}"))?;
        self.server(
            &name,
            service,
            ("rcl_interfaces", ty),
            parameter_service_qos(),
        )
    }

    fn server<Req, Resp>(
        &mut self,
        name: &Name,
        what: &str,
        (pkg, ty): (&str, &str),
        qos: QosProfile,
    ) -> Result<Server<Req, Resp>>
    where
        Req: Message + Clone + 'static,
        Resp: Message + 'static,
    {
        self.node
            .create_server(
                ServiceMapping::Enhanced,
                name,
                &ServiceTypeName::new(pkg, ty),
                qos.clone(),
                qos,
            )
            .map_err(|e| anyhow!("cannot create the {what} service: {e:?}"))
    }

    /// An action server on `name`, with [`action_server_qos`].
    pub fn action_server<G, R, F>(
        &mut self,
        name: &str,
        (pkg, ty): (&str, &str),
    ) -> Result<ActionServer<G, R, F>>
    where
        G: Message + Clone + 'static,
        R: Message + Clone + 'static,
        F: Message + 'static,
    {
        let ros = self.name(name)?;
        self.node
            .create_action_server(
                ServiceMapping::Enhanced,
                &ros,
                &ActionTypeName::new(pkg, ty),
                action_server_qos(),
            )
            .map_err(|e| anyhow!("cannot create the {pkg}/{ty} action server {ros}: {e:?}"))
    }

    /// An action client of `name`, with [`action_client_qos`].
    pub fn action_client<G, R, F>(
        &mut self,
        name: &str,
        (pkg, ty): (&str, &str),
    ) -> Result<ActionClient<G, R, F>>
    where
        G: Message + Clone + 'static,
        R: Message + Clone + 'static,
        F: Message + 'static,
    {
        let ros = self.name(name)?;
        self.node
            .create_action_client(
                ServiceMapping::Enhanced,
                &ros,
                &ActionTypeName::new(pkg, ty),
                action_client_qos(),
            )
            .map_err(|e| anyhow!("cannot create the {pkg}/{ty} action client {ros}: {e:?}"))
    }
}

/// Answers every request of one service until the stream ends.
pub async fn serve<Req, Resp, F>(server: &Server<Req, Resp>, what: &str, answer: impl Fn(Req) -> F)
where
    Req: Message + Clone + 'static,
    Resp: Message + 'static,
    F: std::future::Future<Output = Resp>,
{
    let stream = server.receive_request_stream();
    pin_mut!(stream);
    while let Some(item) = stream.next().await {
        match item {
            Ok((id, request)) => {
                let response = answer(request).await;
                if let Err(e) = server.async_send_response(id, response).await {
                    tracing::warn!("cannot answer {what}: {e:?}");
                }
            }
            Err(e) => tracing::warn!("bad {what} request: {e:?}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The profiles as the node wrote them before they were made here.
    #[test]
    fn the_profiles_keep_the_values_the_node_used() {
        let before = QosProfile::publisher_default()
            .reliability_reliable(WhenFull::DEFAULT)
            .history(History::KeepLast { depth: 10 });
        assert_eq!(publisher_qos(), before);
        assert_eq!(service_qos(), before);
        assert_eq!(
            parameter_service_qos(),
            QosProfile::publisher_default().history(History::KeepLast { depth: 1 })
        );
        assert_eq!(subscription_qos(Reliability::Reliable, 10, false), before);
        let server = action_server_qos();
        for qos in [
            server.goal_service,
            server.result_service,
            server.cancel_service,
            server.feedback_publisher,
        ] {
            assert_eq!(qos, before);
        }
        assert_eq!(
            server.status_publisher,
            QosProfile::publisher_default()
                .reliability_reliable(WhenFull::DEFAULT)
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1 })
        );
        let client = action_client_qos();
        for qos in [
            client.goal_service,
            client.result_service,
            client.cancel_service,
            client.feedback_subscription,
            client.status_subscription,
        ] {
            assert_eq!(qos, before);
        }
    }
}
