//! Batches made ahead of the consumer: the trainer's on-the-fly data.
//!
//! A [`PairStream`] owns a background thread that fills a bounded queue with
//! batches of pairs (each batch made in parallel by rayon), so generation
//! overlaps with the consumer's work, as Keras data generators do for the
//! thesis. Batch `b` holds pairs `b * batch_size ..` of the seed, so the
//! stream is deterministic. Dropping the stream stops the thread.

use crate::error::{Error, Result};
use crate::sim::pairs::{Grouping, Pair, PairSource};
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
        Self::grouped(generator, seed, batch_size, None, first_batch, ahead)
    }

    /// Like [`Self::new`], but with a [`Grouping`] of more than one pair a
    /// batch is `batch_size / size` groups: batch `b` holds groups
    /// `b * batch_size / size ..` of the seed. The batch size must be a
    /// multiple of the group size.
    pub fn grouped(
        generator: Arc<dyn PairSource>,
        seed: u64,
        batch_size: usize,
        grouping: Option<Grouping>,
        first_batch: u64,
        ahead: usize,
    ) -> Result<Self> {
        if batch_size == 0 {
            return Err(Error::invalid("batch size must be at least 1"));
        }
        let grouping = grouping.filter(|g| g.size > 1);
        if let Some(g) = grouping
            && !batch_size.is_multiple_of(g.size)
        {
            return Err(Error::invalid(format!(
                "batch size {batch_size} is not a multiple of the group size {}",
                g.size
            )));
        }
        let (tx, rx): (SyncSender<Result<Vec<Pair>>>, _) = sync_channel(ahead.max(1));
        let worker = std::thread::Builder::new()
            .name("marsloc-pairs".into())
            .spawn(move || {
                let mut b = first_batch;
                loop {
                    let batch = match grouping {
                        None => generator.batch(seed, b * batch_size as u64, batch_size),
                        Some(g) => {
                            let n = batch_size / g.size;
                            generator.groups(seed, b * n as u64, n, g)
                        }
                    };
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
        assert!(PairStream::new(g.clone(), 0, 0, 0, 1).is_err());

        // Grouped: batch 1 of 2 groups of 3 is groups 2 and 3.
        let grouping = Grouping {
            size: 3,
            radius_m: 10.0,
        };
        let mut s = PairStream::grouped(g.clone(), 5, 6, Some(grouping), 1, 1).unwrap();
        // (Places compared: local maps hold NaN, which never equals itself.)
        let place = |p: &Pair| (p.x, p.y, p.dx, p.dy);
        let places = |v: &[Pair]| v.iter().map(place).collect::<Vec<_>>();
        let batch = s.next_batch().unwrap();
        assert_eq!(
            places(&batch),
            places(&g.groups(5, 2, 2, grouping).unwrap())
        );
        assert_eq!(
            places(&batch[3..]),
            places(&g.group(5, 3, grouping).unwrap())
        );
        let err = PairStream::grouped(g, 5, 4, Some(grouping), 0, 1)
            .err()
            .unwrap();
        assert!(
            err.to_string()
                .contains("not a multiple of the group size 3"),
            "{err}"
        );
    }
}
