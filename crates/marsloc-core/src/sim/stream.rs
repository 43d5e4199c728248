//! Batches made ahead of the consumer: the trainer's on-the-fly data.
//!
//! A [`PairStream`] owns a background thread that fills a bounded queue with
//! batches of pairs (each batch made in parallel by rayon), so generation
//! overlaps with the consumer's work, as Keras data generators do for the
//! thesis. Batch `b` holds pairs `b * batch_size ..` of the seed, so the
//! stream is deterministic. Dropping the stream stops the thread.

use crate::error::{Error, Result};
use crate::sim::pairs::{Pair, PairSource};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

/// An endless, deterministic stream of pair batches made in the background.
pub struct PairStream {
    receiver: Option<Receiver<Result<Vec<Pair>>>>,
    worker: Option<JoinHandle<()>>,
}

impl PairStream {
    /// Starts making batches of `batch_size` pairs of `seed` from batch
    /// `first_batch` on, keeping up to `ahead` batches queued.
    pub fn new(
        generator: Arc<dyn PairSource>,
        seed: u64,
        batch_size: usize,
        first_batch: u64,
        ahead: usize,
    ) -> Result<Self> {
        if batch_size == 0 {
            return Err(Error::invalid("batch size must be at least 1"));
        }
        let (tx, rx): (SyncSender<Result<Vec<Pair>>>, _) = sync_channel(ahead.max(1));
        let worker = std::thread::Builder::new()
            .name("marsloc-pairs".into())
            .spawn(move || {
                let mut b = first_batch;
                loop {
                    let batch = generator.batch(seed, b * batch_size as u64, batch_size);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        return; // consumer gone, or an error delivered
                    }
                    b += 1;
                }
            })
            .map_err(|e| Error::invalid(format!("cannot start the pair thread: {e}")))?;
        Ok(Self {
            receiver: Some(rx),
            worker: Some(worker),
        })
    }

    /// The next batch (blocks until it is ready).
    pub fn next_batch(&mut self) -> Result<Vec<Pair>> {
        self.receiver
            .as_ref()
            .and_then(|r| r.recv().ok())
            .unwrap_or_else(|| Err(Error::invalid("the pair thread stopped")))
    }
}

impl Drop for PairStream {
    fn drop(&mut self) {
        // Closing the channel makes the worker's next send fail and return.
        self.receiver = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

impl Iterator for PairStream {
    type Item = Result<Vec<Pair>>;

    fn next(&mut self) -> Option<Self::Item> {
        Some(self.next_batch())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::pairs::{PairGenerator, SimConfig};
    use crate::sim::terrain::{TerrainConfig, synthesize};

    #[test]
    fn stream_matches_direct_batches_and_stops_on_drop() {
        let dem = synthesize(&TerrainConfig {
            width: 160,
            height: 160,
            seed: 3,
            ..Default::default()
        })
        .unwrap();
        let g = Arc::new(PairGenerator::new(&dem, SimConfig::default()).unwrap());
        let mut s = PairStream::new(g.clone(), 5, 4, 2, 2).unwrap();
        let first = s.next_batch().unwrap();
        let direct = g.batch(5, 8, 4).unwrap();
        assert_eq!(first.len(), 4);
        assert_eq!((first[0].x, first[3].dy), (direct[0].x, direct[3].dy));
        let second = s.next().unwrap().unwrap();
        assert_eq!(second[0].x, g.pair(5, 12).unwrap().x);
        drop(s); // joins the worker; a hang here would fail the test run
        assert!(PairStream::new(g, 0, 0, 0, 1).is_err());
    }
}
