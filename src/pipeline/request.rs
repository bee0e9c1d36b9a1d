//! One observation's front-end work, prepared on the host: Qwen3-VL's
//! request (token ids, image mask, pixel values, shape), the VAE encoder's
//! input when the condition latent is computed, and the key its results are
//! cached under.

use std::hash::{Hash, Hasher};
use std::sync::Arc;

use crate::images::{canvas_image, Rgb8};
use crate::models::qwen3vl::engine::{VlEngine, VlRequest};
use crate::models::wan_vae::config::WanVaeConfig;
use crate::models::wan_vae::reference::Feature;
use crate::Result;

/// What the front-end results of an observation depend on, compared byte
/// for byte: the instruction and every image (size and pixels), in prompt
/// order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CacheKey {
    pub prompt: String,
    pub images: Vec<Rgb8>,
}

impl Hash for CacheKey {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.prompt.hash(state);
        for img in &self.images {
            (img.width, img.height).hash(state);
            img.data.hash(state);
        }
    }
}

impl CacheKey {
    /// Host bytes the key holds (counted against the cache's byte bound).
    pub fn bytes(&self) -> usize {
        self.prompt.len() + self.images.iter().map(|i| i.data.len()).sum::<usize>()
    }
}

/// The VAE encoder's input of one observation: the camera image at the
/// canvas size, in [-1, 1], `[3, H, W]`.
#[derive(Debug, Clone)]
pub struct CondInput {
    pub image: Feature,
}

impl CondInput {
    /// The camera image as the VAE's input: resized to `canvas`
    /// (Catmull-Rom, unless it is that size already) and mapped to [-1, 1],
    /// as `ewam vae encode` prepares it.
    pub fn new(cfg: &WanVaeConfig, (h, w): (usize, usize), img: &Rgb8) -> Result<CondInput> {
        Ok(CondInput {
            image: canvas_image(cfg, img, h, w)?,
        })
    }
}

/// Something a request keeps alive for as long as it lives (a server's
/// lease on its budget of decoded pixels), opaque to the pipeline.
#[derive(Clone)]
pub struct Hold(pub Arc<dyn std::any::Any + Send + Sync>);

impl std::fmt::Debug for Hold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Hold")
    }
}

/// One observation's front-end work.
#[derive(Debug, Clone)]
pub struct FrontRequest {
    /// Prompt ids, image mask, pixel values and shape, as
    /// [`VlEngine::prepare`] makes them.
    pub request: VlRequest,
    pub key: Arc<CacheKey>,
    /// The VAE's input, when the front end computes the condition latent
    /// (a bundle; `None` when the observation carries its own).
    pub cond: Option<CondInput>,
    /// Released when the request (and every clone) is dropped.
    pub hold: Option<Hold>,
}

impl FrontRequest {
    /// Prepare `images` (in prompt order; the first is the camera image)
    /// and `prompt` for `vl`, and with `vae` (its configuration and canvas)
    /// the camera image for the VAE encoder.
    pub fn new(
        vl: &VlEngine,
        vae: Option<(&WanVaeConfig, (usize, usize))>,
        images: Vec<Rgb8>,
        prompt: &str,
    ) -> Result<FrontRequest> {
        let request = vl.prepare(&images, prompt)?;
        FrontRequest::with_request(request, vae, images, prompt)
    }

    /// [`FrontRequest::new`] of a request already prepared from `images`
    /// and `prompt`.
    pub fn with_request(
        request: VlRequest,
        vae: Option<(&WanVaeConfig, (usize, usize))>,
        images: Vec<Rgb8>,
        prompt: &str,
    ) -> Result<FrontRequest> {
        let cond = match (vae, images.first()) {
            (Some((cfg, canvas)), Some(first)) => Some(CondInput::new(cfg, canvas, first)?),
            _ => None,
        };
        let key = Arc::new(CacheKey {
            prompt: prompt.to_string(),
            images,
        });
        Ok(FrontRequest {
            request,
            key,
            cond,
            hold: None,
        })
    }

    /// N: the prompt's tokens (the sample's VL rows).
    pub fn tokens(&self) -> usize {
        self.request.prompt.ids.len()
    }

    /// `vl.image_mask [N]` (1 = image token).
    pub fn image_mask(&self) -> Vec<u8> {
        let m = &self.request.prompt.image_mask;
        m.iter().map(|&b| u8::from(b)).collect()
    }
}
