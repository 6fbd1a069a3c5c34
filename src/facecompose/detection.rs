//! Face detection off the streaming thread: the element hands a copy of the luma to a
//! worker thread and picks the boxes up on a later frame, so that frames pass on time
//! while a detection runs.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crate::engine::detect::{DETECTOR_MAX_SIDE, FaceBox, FaceDetector};
use crate::engine::image::ImageView;

#[derive(Default)]
struct Slot {
    /// A luma image waiting for the worker: data, width, height, and its frame's time.
    request: Option<(Vec<u8>, usize, usize, f64)>,
    /// Frame pixels per pixel of the queued image.
    scale: f32,
    /// Bumped by a discontinuity: a detection started before it is dropped.
    generation: u64,
    /// The last detection's boxes and the time of its frame.
    result: Option<(Vec<FaceBox>, f64)>,
    /// Buffers handed back for reuse.
    spare: Vec<u8>,
    busy: bool,
    quit: bool,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
}

/// The detection thread of one element instance.
pub struct DetectionWorker {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl DetectionWorker {
    pub fn new() -> std::io::Result<DetectionWorker> {
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot::default()),
            wake: Condvar::new(),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("facecompose-detect".into())
            .spawn(move || run(&s))?;
        Ok(DetectionWorker {
            shared,
            thread: Some(thread),
        })
    }

    /// Whether a detection is queued or running.
    pub fn busy(&self) -> bool {
        let slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.busy || slot.request.is_some()
    }

    /// Queues a detection on a copy of `luma` (channel 0 of the view) reduced by an
    /// integer factor to at most about [`DETECTOR_MAX_SIDE`] pixels (the detector works
    /// at that size anyway, and the copy stays cheap on the streaming thread), unless a
    /// detection is queued or running. Returns whether it was queued.
    pub fn request(&self, luma: &ImageView, time: f64) -> bool {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        if slot.busy || slot.request.is_some() {
            return false;
        }
        let step = (luma.width.max(luma.height) / DETECTOR_MAX_SIDE).max(1);
        let (w, h) = (luma.width / step, luma.height / step);
        let mut data = std::mem::take(&mut slot.spare);
        data.clear();
        data.reserve(w * h);
        for y in 0..h {
            data.extend((0..w).map(|x| {
                // The mean of the step × step block (a 2×2 subsample of it).
                let (x0, y0) = (x * step, y * step);
                let (x1, y1) = (x0 + step / 2, y0 + step / 2);
                let sum = luma.get(x0, y0, 0) as u32
                    + luma.get(x1, y0, 0) as u32
                    + luma.get(x0, y1, 0) as u32
                    + luma.get(x1, y1, 0) as u32;
                ((sum + 2) / 4) as u8
            }));
        }
        slot.scale = step as f32;
        slot.request = Some((data, w, h, time));
        self.shared.wake.notify_one();
        true
    }

    /// The boxes of the last finished detection and its frame's time, once.
    pub fn take_result(&self) -> Option<(Vec<FaceBox>, f64)> {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.result.take()
    }

    /// Drops a queued request and any result (a discontinuity).
    pub fn clear(&self) {
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((data, ..)) = slot.request.take() {
            slot.spare = data;
        }
        slot.result = None;
        slot.generation += 1;
    }
}

fn run(shared: &Shared) {
    let mut detector = FaceDetector::new(DETECTOR_MAX_SIDE);
    loop {
        let (data, w, h, time, generation, scale) = {
            let mut slot = shared.slot.lock().unwrap_or_else(|e| e.into_inner());
            loop {
                if slot.quit {
                    return;
                }
                if let Some((d, w, h, t)) = slot.request.take() {
                    slot.busy = true;
                    break (d, w, h, t, slot.generation, slot.scale);
                }
                slot = shared.wake.wait(slot).unwrap_or_else(|e| e.into_inner());
            }
        };
        let mut faces = match ImageView::new(&data, w, h, w, 1) {
            Ok(view) => detector.detect(&view),
            Err(_) => Vec::new(),
        };
        for f in &mut faces {
            f.x *= scale;
            f.y *= scale;
            f.width *= scale;
            f.height *= scale;
        }
        let mut slot = shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        slot.busy = false;
        slot.spare = data;
        if !slot.quit && slot.generation == generation {
            slot.result = Some((faces, time));
        }
    }
}

impl Drop for DetectionWorker {
    fn drop(&mut self) {
        {
            let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
            slot.quit = true;
        }
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
