//! The display client. Every mode runs one [`core::DisplayCore`]: every vsync it takes the
//! newest 2.5D frames (never waiting for one), reprojects them to the current eyes and
//! presents them. A mode is a clock and a presenter:
//!
//! - headless: a simulated vsync clock, an offscreen buffer ([`core::headless`]);
//! - [`window`]: winit + a wgpu surface (Fifo), mono orbit or powerwall stereo;
//! - [`xr`]: OpenXR's `xrWaitFrame` and swapchain images.

pub mod core;
pub mod path;
pub mod powerwall;
pub mod tracker;
pub mod wall_file;
pub mod window;
pub mod xr;

pub use self::core::headless::HeadlessOptions;
