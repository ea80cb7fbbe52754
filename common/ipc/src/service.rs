//! The iceoryx2 service variant every port of this crate is opened with: iceoryx2's inter-process
//! `ipc::Service` in all that crosses a process boundary (shared memory, connections, events,
//! monitoring, the reactor, the on-disk naming), so its ports interoperate with any other
//! `ipc::Service` process, and [`Pooled`] as its in-process thread-safety policy, so a loan does
//! not allocate (see [`crate::pooled`]).

use std::fmt::Debug;

use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::{
    bag, dynamic_storage, event, hash, monitoring, reactor, resizable_shared_memory, serialize,
    shared_memory, static_storage, zero_copy_connection,
};

use crate::pooled::Pooled;

/// `ipc::Service` of iceoryx2 0.10 with a recycling thread-safety policy (one thread per port,
/// as `ipc::Service`).
#[derive(Debug, Clone)]
pub struct Service;

/// Each associated type but the thread-safety policy is the one `iceoryx2::service::ipc::Service`
/// names; `service_types_match_iceoryx2_ipc` checks that they stay so.
impl iceoryx2::service::Service for Service {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::recommended::Ipc;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = Pooled<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<Service> for Service {}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::service::Service as IoxService;
    use iceoryx2::service::ipc;
    use std::any::TypeId;

    fn same<A: 'static, B: 'static>(what: &str) {
        assert_eq!(
            TypeId::of::<A>(),
            TypeId::of::<B>(),
            "{what} differs from iceoryx2's ipc::Service: processes would not interoperate"
        );
    }

    #[test]
    fn service_types_match_iceoryx2_ipc() {
        type I = ipc::Service;
        type S = Service;
        same::<<S as IoxService>::StaticStorage, <I as IoxService>::StaticStorage>("StaticStorage");
        same::<<S as IoxService>::ConfigSerializer, <I as IoxService>::ConfigSerializer>(
            "ConfigSerializer",
        );
        same::<
            <S as IoxService>::PersistentDynamicStorage<u64>,
            <I as IoxService>::PersistentDynamicStorage<u64>,
        >("PersistentDynamicStorage");
        same::<<S as IoxService>::Bag, <I as IoxService>::Bag>("Bag");
        same::<<S as IoxService>::DynamicStorage<u64>, <I as IoxService>::DynamicStorage<u64>>(
            "DynamicStorage",
        );
        same::<<S as IoxService>::ServiceNameHasher, <I as IoxService>::ServiceNameHasher>(
            "ServiceNameHasher",
        );
        same::<<S as IoxService>::SharedMemory, <I as IoxService>::SharedMemory>("SharedMemory");
        same::<<S as IoxService>::ResizableSharedMemory, <I as IoxService>::ResizableSharedMemory>(
            "ResizableSharedMemory",
        );
        same::<<S as IoxService>::Connection, <I as IoxService>::Connection>("Connection");
        same::<<S as IoxService>::Event, <I as IoxService>::Event>("Event");
        same::<<S as IoxService>::Monitoring, <I as IoxService>::Monitoring>("Monitoring");
        same::<<S as IoxService>::Reactor, <I as IoxService>::Reactor>("Reactor");
        same::<<S as IoxService>::BlackboardMgmt<u64>, <I as IoxService>::BlackboardMgmt<u64>>(
            "BlackboardMgmt",
        );
        same::<<S as IoxService>::BlackboardPayload, <I as IoxService>::BlackboardPayload>(
            "BlackboardPayload",
        );
        same::<<S as IoxService>::UniqueId, <I as IoxService>::UniqueId>("UniqueId");
    }
}
