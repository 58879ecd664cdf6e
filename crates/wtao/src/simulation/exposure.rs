//! The long-exposure PSF off the loop's critical path: with more than one thread, each PSF
//! frame's residual is handed to a thread of its own that adds the frames in order (so the
//! image is the same as inline); the residual buffers go back and forth, nothing is allocated
//! after the first few.

use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use crate::optics::psf::Imager;
use crate::{Error, Result};

/// Residual frames that may wait for the PSF thread before the loop waits for it.
const QUEUE: usize = 4;

/// The long exposure being accumulated: inline or on its own thread.
pub(crate) enum Exposure {
    Inline(Imager),
    Worker {
        frames: SyncSender<Vec<f64>>,
        spare: Receiver<Vec<f64>>,
        done: JoinHandle<Result<Imager>>,
    },
}

impl Exposure {
    /// `imager` accumulated inline, or on a thread of its own when `threaded`.
    pub(crate) fn new(mut imager: Imager, threaded: bool) -> Result<Exposure> {
        if !threaded {
            return Ok(Exposure::Inline(imager));
        }
        let (frames, queue) = sync_channel::<Vec<f64>>(QUEUE);
        let (give_back, spare) = sync_channel::<Vec<f64>>(QUEUE + 2);
        let done = std::thread::Builder::new()
            .name("wtao-psf".into())
            .spawn(move || {
                for residual in queue {
                    imager.add_frame(&residual)?;
                    // The loop may have stopped taking buffers back; then this one is dropped.
                    let _ = give_back.try_send(residual);
                }
                Ok(imager)
            })
            .map_err(|e| Error::invalid("PSF thread", e, "could not be started"))?;
        Ok(Exposure::Worker {
            frames,
            spare,
            done,
        })
    }

    /// Adds one frame's residual OPD (metres, per valid pupil point) to the exposure.
    pub(crate) fn add(&mut self, residual: &[f64]) -> Result<()> {
        match self {
            Exposure::Inline(imager) => imager.add_frame(residual),
            Exposure::Worker { frames, spare, .. } => {
                let mut buf = spare.try_recv().unwrap_or_default();
                buf.clear();
                buf.extend_from_slice(residual);
                // A closed queue means the thread stopped on an error, which finish() returns.
                let _ = frames.send(buf);
                Ok(())
            }
        }
    }

    /// The imager with every frame added (waiting for the PSF thread), or its first error.
    pub(crate) fn finish(self) -> Result<Imager> {
        match self {
            Exposure::Inline(imager) => Ok(imager),
            Exposure::Worker { frames, done, .. } => {
                drop(frames);
                done.join()
                    .map_err(|_| Error::invalid("PSF thread", "panicked", "must finish"))?
            }
        }
    }
}
