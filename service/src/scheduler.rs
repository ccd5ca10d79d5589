//! The bounded work queue between the receive loop and the workers, fair across clients.
//!
//! Jobs wait in one queue per client; workers take them round-robin over clients, so a client
//! with many requests in flight cannot make a client with one wait behind all of them. When
//! the queue is full, a newcomer whose client holds fewer queued jobs than the busiest client
//! takes the busiest client's newest job's place (that job is refused with `overloaded`);
//! otherwise the newcomer is refused. A flood therefore only ever refuses the flooder.

use std::collections::{HashMap, VecDeque};
use std::sync::{Condvar, Mutex};

/// Outcome of [`FairQueue::push`].
#[derive(Debug)]
pub enum Admission<J> {
    /// Queued.
    Queued,
    /// Queued in place of this job of the busiest client, which the caller must refuse.
    QueuedEvicting(J),
    /// Not queued (full, and this client already holds its share, or closed).
    Refused(J),
}

struct State<J> {
    per_client: HashMap<u128, VecDeque<J>>,
    /// Clients with queued jobs, in serving order; each appears once.
    turn: VecDeque<u128>,
    len: usize,
    closed: bool,
}

pub struct FairQueue<J> {
    state: Mutex<State<J>>,
    ready: Condvar,
    capacity: usize,
}

impl<J> FairQueue<J> {
    pub fn new(capacity: usize) -> Self {
        FairQueue {
            state: Mutex::new(State {
                per_client: HashMap::new(),
                turn: VecDeque::new(),
                len: 0,
                closed: false,
            }),
            ready: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Jobs waiting now.
    pub fn len(&self) -> usize {
        self.lock().len
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<J>> {
        // A worker that panicked while holding the lock leaves consistent state (every
        // mutation below completes before unlocking), so poisoning is ignored.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn push(&self, client: u128, job: J) -> Admission<J> {
        let mut s = self.lock();
        if s.closed {
            return Admission::Refused(job);
        }
        let mut evicted = None;
        if s.len >= self.capacity {
            let own = s.per_client.get(&client).map_or(0, VecDeque::len);
            let busiest = s
                .per_client
                .iter()
                .map(|(k, q)| (*k, q.len()))
                .max_by_key(|(_, len)| *len);
            match busiest {
                Some((victim, longest)) if longest > own + 1 => {
                    let queue = s.per_client.get_mut(&victim).expect("busiest exists");
                    evicted = queue.pop_back();
                    if queue.is_empty() {
                        s.per_client.remove(&victim);
                        s.turn.retain(|k| *k != victim);
                    }
                    s.len -= 1;
                }
                _ => return Admission::Refused(job),
            }
        }
        let queue = s.per_client.entry(client).or_default();
        let was_empty = queue.is_empty();
        queue.push_back(job);
        if was_empty {
            s.turn.push_back(client);
        }
        s.len += 1;
        drop(s);
        self.ready.notify_one();
        match evicted {
            Some(job) => Admission::QueuedEvicting(job),
            None => Admission::Queued,
        }
    }

    /// Next job, round-robin over clients; blocks while empty. `None` once closed and drained.
    pub fn pop(&self) -> Option<J> {
        let mut s = self.lock();
        loop {
            if let Some(client) = s.turn.pop_front() {
                let queue = s
                    .per_client
                    .get_mut(&client)
                    .expect("turn lists queued clients");
                let job = queue.pop_front().expect("queued clients have jobs");
                if queue.is_empty() {
                    s.per_client.remove(&client);
                } else {
                    s.turn.push_back(client);
                }
                s.len -= 1;
                return Some(job);
            }
            if s.closed {
                return None;
            }
            s = self.ready.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// No more pushes; workers drain what is queued, then `pop` returns `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Closes the queue and takes every queued job at once (in serving order), so no worker
    /// starts one of them: `pop` returns `None` from now on.
    pub fn close_taking_queued(&self) -> Vec<J> {
        let mut s = self.lock();
        s.closed = true;
        let mut jobs = Vec::with_capacity(s.len);
        while let Some(client) = s.turn.pop_front() {
            let queue = s
                .per_client
                .get_mut(&client)
                .expect("turn lists queued clients");
            jobs.push(queue.pop_front().expect("queued clients have jobs"));
            if queue.is_empty() {
                s.per_client.remove(&client);
            } else {
                s.turn.push_back(client);
            }
        }
        s.len = 0;
        drop(s);
        self.ready.notify_all();
        jobs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serves_clients_round_robin() {
        let q = FairQueue::new(10);
        for j in 0..4 {
            assert!(matches!(q.push(1, (1, j)), Admission::Queued));
        }
        assert!(matches!(q.push(2, (2, 0)), Admission::Queued));
        assert!(matches!(q.push(2, (2, 1)), Admission::Queued));
        let order: Vec<_> = (0..6).map(|_| q.pop().unwrap()).collect();
        assert_eq!(order, vec![(1, 0), (2, 0), (1, 1), (2, 1), (1, 2), (1, 3)]);
    }

    #[test]
    fn a_full_queue_evicts_the_busiest_clients_newest_job() {
        let q = FairQueue::new(3);
        for j in 0..3 {
            assert!(matches!(q.push(1, j), Admission::Queued));
        }
        // The flooder is refused once full...
        assert!(matches!(q.push(1, 3), Admission::Refused(3)));
        // ...a newcomer takes the flooder's newest slot.
        assert!(matches!(q.push(2, 100), Admission::QueuedEvicting(2)));
        assert_eq!(q.len(), 3);
        // Balanced enough now: another newcomer job is refused, not evicting.
        assert!(matches!(q.push(2, 101), Admission::Refused(101)));
        assert_eq!(q.pop(), Some(0));
        assert_eq!(q.pop(), Some(100));
        assert_eq!(q.pop(), Some(1));
    }

    #[test]
    fn close_drains_then_ends() {
        let q = FairQueue::new(2);
        assert!(matches!(q.push(1, 7), Admission::Queued));
        q.close();
        assert!(matches!(q.push(1, 8), Admission::Refused(8)));
        assert_eq!(q.pop(), Some(7));
        assert_eq!(q.pop(), None);
    }

    #[test]
    fn close_taking_queued_leaves_nothing_for_the_workers() {
        let q = FairQueue::new(5);
        for (client, job) in [(1, 10), (1, 11), (2, 20)] {
            assert!(matches!(q.push(client, job), Admission::Queued));
        }
        assert_eq!(q.close_taking_queued(), vec![10, 20, 11]);
        assert_eq!(q.len(), 0);
        assert_eq!(q.pop(), None);
        assert!(matches!(q.push(3, 30), Admission::Refused(30)));
    }

    #[test]
    fn pop_blocks_until_a_push() {
        let q = std::sync::Arc::new(FairQueue::new(2));
        let q2 = std::sync::Arc::clone(&q);
        let t = std::thread::spawn(move || q2.pop());
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert!(matches!(q.push(5, 42), Admission::Queued));
        assert_eq!(t.join().unwrap(), Some(42));
    }
}
