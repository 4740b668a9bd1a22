//! Demonstration data: episodes as MCAP files ([`episode`]), the training window at one
//! frame (observation, the frames at t+8 and t+16, the next 16 actions), datasets over a
//! folder with a prefetch thread, normalisation statistics of a folder, and generated
//! batches of the right shapes ([`synthetic`]) for smoke runs and tests.

pub mod episode;
pub mod synthetic;

mod dataset;
mod stats;
mod window;

pub use dataset::{Dataset, EpisodeEntry, Prefetcher, episode_batch, frame_batch, index_dir, task_names};
pub(crate) use window::resize_rgb;
pub use window::{LiveFrame, Window, collate, fit_episode, live_observation, resize_plane, resize_rgb8, window};
