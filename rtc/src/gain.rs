//! The one matrix of the critical path, c_k = K·s_k + b_k: K = g·R for the
//! integrator and K = g·((1−m)·I + m·F₀)·R = g(1−m)·R + g·m·(F₀R) for the
//! predictor (at the predictor law's own g), in the precision the product reads (config
//! realtime.gain_precision).
//!
//! Both are made for one control law and one filter ([`GainRequest`]). The
//! service prepares them on a thread of their own whenever either changes
//! ([`Gains::prepare`], 2 × M × 2N multiply-adds and the rounding, ≈ 0.2 ms
//! at Keck size) and hands them to the real-time thread, which installs them
//! between frames ([`crate::Pipeline::install_gains`]); until they arrive its
//! frames take the two products r = R·s and F₀·x, the same law.

pub use config::GainPrecision;

/// What a [`Gains`] is made for: the integrator's gain g, the predictor
/// law's gain and mix m as the step reads them (f32; the predictor's may
/// be its filter's choice, [`crate::law::LawChoice`]), and the filter whose
/// F₀R the predictor's K holds (none: the integrator's K only).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GainRequest {
    pub gain: f32,
    pub predictor_gain: f32,
    pub mix: f32,
    pub filter: Option<u64>,
    /// The modal gains whose G·R the integrator's K holds instead of g·R
    /// ([`crate::modal_gain`]; none: the scalar gain).
    pub modal: Option<u64>,
}

impl GainRequest {
    /// The same request, bit for bit (a NaN never matches).
    pub fn same(&self, other: &GainRequest) -> bool {
        self.gain.to_bits() == other.gain.to_bits()
            && self.predictor_gain.to_bits() == other.predictor_gain.to_bits()
            && self.mix.to_bits() == other.mix.to_bits()
            && self.filter == other.filter
            && self.modal == other.modal
    }
}

/// The integrator's K and the predictor's K for one [`GainRequest`].
pub struct Gains {
    integrator: Gain,
    predictor: Gain,
    /// What they hold; None before the first [`Gains::prepare`].
    made_for: Option<GainRequest>,
}

impl Gains {
    /// Two M × 2N matrices of zeros in `precision` (allocates: off the
    /// real-time thread). They fit no request until prepared.
    pub fn new(rows: usize, cols: usize, precision: GainPrecision) -> Gains {
        Gains {
            integrator: Gain::new(rows, cols, precision),
            predictor: Gain::new(rows, cols, precision),
            made_for: None,
        }
    }

    /// (rows, cols, precision): what [`Gains::new`] was given.
    pub fn shape(&self) -> (usize, usize, GainPrecision) {
        let g = &self.integrator;
        (g.rows, g.cols, g.precision())
    }

    /// Make K for `request` from the reconstructor R (M × 2N, row-major) and,
    /// for the predictor, F₀R of the filter `request.filter` names
    /// (`head_reconstructor`, the same shape; None or another shape: the
    /// request is made for the integrator alone, `filter` None). The
    /// integrator's K is the modal gains' G·R (`modal`, the same shape) when
    /// the request names them, g·R otherwise. Allocation-free.
    pub fn prepare(
        &mut self,
        request: GainRequest,
        reconstructor: &[f32],
        head_reconstructor: Option<&[f32]>,
        modal: Option<&[f32]>,
    ) {
        assert_eq!(
            reconstructor.len(),
            self.integrator.full.len(),
            "R must be M × 2N"
        );
        let GainRequest {
            gain,
            predictor_gain,
            mix,
            ..
        } = request;
        let modal = modal.filter(|k| k.len() == reconstructor.len() && request.modal.is_some());
        match modal {
            Some(k) => self.integrator.full.copy_from_slice(k),
            None => {
                for (k, r) in self.integrator.full.iter_mut().zip(reconstructor) {
                    *k = gain * r;
                }
            }
        }
        self.integrator.round();
        let head = head_reconstructor
            .filter(|h| h.len() == reconstructor.len() && request.filter.is_some());
        if let Some(head) = head {
            let (direct, predicted) = (predictor_gain * (1.0 - mix), predictor_gain * mix);
            for ((k, r), h) in self.predictor.full.iter_mut().zip(reconstructor).zip(head) {
                *k = direct * r + predicted * h;
            }
            self.predictor.round();
        }
        self.made_for = Some(GainRequest {
            filter: head.and(request.filter),
            modal: modal.and(request.modal),
            ..request
        });
    }

    /// What they hold (None: nothing yet).
    pub fn made_for(&self) -> Option<GainRequest> {
        self.made_for
    }

    /// Whether they were made for exactly `request`.
    pub fn fit(&self, request: &GainRequest) -> bool {
        self.made_for.is_some_and(|m| m.same(request))
    }

    /// The integrator's K, if made for `request`'s gain and modal gains.
    pub(crate) fn integrator(&self, request: &GainRequest) -> Option<&Gain> {
        self.made_for
            .filter(|m| m.gain.to_bits() == request.gain.to_bits() && m.modal == request.modal)
            .map(|_| &self.integrator)
    }

    /// The predictor's K, if made for exactly `request` (a filter named).
    pub(crate) fn predictor(&self, request: &GainRequest) -> Option<&Gain> {
        (request.filter.is_some() && self.fit(request)).then_some(&self.predictor)
    }
}

/// One matrix K of the critical path: its f32 values, and the copy the
/// product reads when it reads a reduced precision.
pub(crate) struct Gain {
    full: Vec<f32>,
    reduced: Reduced,
    rows: usize,
    cols: usize,
}

enum Reduced {
    None,
    F16(Vec<half::f16>),
    Bf16(kernels::Bf16Matrix),
}

impl Gain {
    fn new(rows: usize, cols: usize, precision: GainPrecision) -> Gain {
        Gain {
            full: vec![0.0; rows * cols],
            reduced: match precision {
                GainPrecision::F32 => Reduced::None,
                GainPrecision::F16 => Reduced::F16(vec![half::f16::ZERO; rows * cols]),
                GainPrecision::Bf16 => Reduced::Bf16(kernels::Bf16Matrix::new(rows, cols)),
            },
            rows,
            cols,
        }
    }

    fn precision(&self) -> GainPrecision {
        match self.reduced {
            Reduced::None => GainPrecision::F32,
            Reduced::F16(_) => GainPrecision::F16,
            Reduced::Bf16(_) => GainPrecision::Bf16,
        }
    }

    /// The reduced copy from `full`, rounded to nearest (allocates nothing).
    fn round(&mut self) {
        match &mut self.reduced {
            Reduced::None => {}
            Reduced::F16(h) => {
                for (h, v) in h.iter_mut().zip(&self.full) {
                    *h = half::f16::from_f32(*v);
                }
            }
            Reduced::Bf16(b) => b.pack(&self.full),
        }
    }

    pub(crate) fn matvec(&self, x: &[f32], y: &mut [f32]) {
        match &self.reduced {
            Reduced::None => kernels::matvec(&self.full, x, y),
            Reduced::F16(h) => kernels::matvec_f16(h, x, y),
            Reduced::Bf16(b) => b.matvec(x, y),
        }
    }

    /// Bring what [`Gain::matvec`] reads into the cache.
    pub(crate) fn prefetch(&self) {
        match &self.reduced {
            Reduced::None => kernels::prefetch(&self.full),
            Reduced::F16(h) => kernels::prefetch(h),
            Reduced::Bf16(b) => kernels::prefetch(b.words()),
        }
    }
}
