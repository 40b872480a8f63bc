"""Grain centres from a tomogram: normalisation -> template correlation -> peaks ->
forward-model least-squares refinement (+ watershed labels and per-grain quality).

Conventions (DESIGN.md section 3): arrays are ``(z, y, x)``; voxel ``i`` covers
``[i - 0.5, i + 0.5)`` and its centre is at coordinate ``i``; every length here is in
**voxels**. Centres are returned as ``(z, y, x)`` columns; :meth:`Detection.to_packing`
gives the packing table (columns x, y, z).

One module per stage
--------------------
:mod:`.levels`
    :func:`validate_volume`; :func:`normalise` -- void and grain grey levels from the two
    main peaks of the histogram (a third phase such as a container wall, smaller than both,
    is ignored), the volume mapped to void 0, grain 1 (float32); :func:`unmodelled_mask` --
    voxels a fitted model cannot explain (a container wall or floor); :func:`field_of_view`
    -- the constant region outside a reconstruction circle; :func:`level_field` and
    :func:`apply_level_field` -- slowly varying grain and void levels (cupping).
:mod:`.locate`
    :func:`template_score` -- FFT correlation (:mod:`xct2kg.fft`) of the mean-free volume with
    a zero-mean "Mexican hat" sphere template ``P(r; R) - (R/R_out)^3 P(r; R_out)`` of the
    given diameter (parameters in one :class:`Template`), pre-blurred; the volume is zero
    padded by ``R_out`` so that grains cut by a face keep a peak, and the template is applied
    analytically in Fourier space. Scores are normalised so an isolated ideal sphere scores 1.
    :func:`find_peaks` -- local maxima with a minimum separation of ``0.7 d`` and an adaptive
    threshold (half the median score of the strongest peaks, at least 0.15), parabolic
    sub-voxel positions. :func:`locate` -- both, slab by slab.
:mod:`.fit`
    :func:`refine` -- global least-squares fit of the forward model

        I(x) = b + (a - b) * sum_i P(|x - c_i|; R_i, s)

    where ``P`` is the analytic profile of a ball of radius ``R`` convolved with an isotropic
    Gaussian of width ``s`` (the voxel's partial-volume box is folded into ``s``:
    ``s^2 = sigma_psf^2 + 1/12``, :func:`model_width`). All centres, one radius (or one per
    grain), the blur and both grey levels are fitted together by a block-Jacobi Gauss-Newton
    iteration: every grain takes its Gauss-Newton step against the residual of the *full*
    model (every neighbour, including grains cut by the faces, whose centres may lie outside
    the volume), the global parameters take a joint Gauss-Newton step, and the model is
    rebuilt. Kernels are numba (:mod:`._kernels`, parallel over z slabs / grains) and only
    visit each grain's local window. Returns a read-only :class:`Fit`.
:mod:`.diameter`
    :func:`autocorrelation_diameter` (first neighbour peak of the image autocorrelation:
    the ``"auto"`` start), :func:`estimate_diameter` (distance transform) and
    :func:`contact_peak` (g(r)).
:mod:`.labels`
    :func:`watershed_labels` (scikit-image): one label per grain from the centres; not
    needed for the centres and off the default path.
:mod:`.pipeline`
    :func:`detect` runs the stages (missed grains are recovered from the residual, duplicates
    dropped, an unmodelled phase masked and refitted); per-grain quality in
    :class:`Detection`: ``score`` (correlation peak), ``residual`` (RMS of the fit residual
    near the grain over the global noise), ``flag`` bits (:data:`FLAG_CUT`,
    :data:`FLAG_OUTSIDE`, :data:`FLAG_POOR_FIT`, :data:`FLAG_ADDED`, :data:`FLAG_UNMODELLED`).
    ``diameter="auto"`` estimates the diameter first and then fits it.
:mod:`.chunked`
    :func:`detect_chunked`: z slabs with halos on dask, for volumes larger than memory.
:mod:`.model`
    The forward model shared by the stages: :func:`sphere_profile`, :func:`render_model`,
    :func:`cramer_rao_rms`, :data:`PV_VARIANCE`.
:mod:`.psf`
    Point spreads other than the isotropic Gaussian: :class:`PointSpread` (anisotropic
    Gaussian, long or short in z; a tabulated edge profile learned from the data by
    :func:`learn_profile`), as the kernels' direction-dependent radial table;
    :func:`fit_point_spread` is the detector's ``psf=`` stage.
:mod:`.container`
    :func:`find_container`: tube axis and inner radius, floor and free surface of a poured
    packing from the image (the ``cylinder`` domain of the detect output).
:mod:`.voxels`
    Anisotropic voxels: :func:`resample_isotropic` to cubic voxels, results in physical
    units.
"""

from .chunked import detect_chunked, plan_slabs
from .container import Container, find_container
from .diameter import autocorrelation_diameter, contact_peak, estimate_diameter
from .fit import Fit, refine
from .labels import watershed_labels
from .levels import (apply_level_field, field_of_view, level_field, normalise, unmodelled_mask,
                     validate_volume)
from .locate import (Template, find_peaks, locate, suppress_close, template_score,
                     visible_fraction_axes)
from .model import (PV_VARIANCE, cramer_rao_rms, model_width, psf_sigma, render_model,
                    sphere_profile)
from .psf import PointSpread, fit_point_spread, learn_profile
from .voxels import resample_isotropic
from .pipeline import (FLAG_ADDED, FLAG_CUT, FLAG_OUTSIDE, FLAG_POOR_FIT, FLAG_UNMODELLED,
                       Detection, detect, face_distance, face_flags)

__all__ = [
    "Detection", "normalise", "template_score", "find_peaks", "locate", "refine", "detect",
    "estimate_diameter", "contact_peak", "autocorrelation_diameter", "field_of_view",
    "level_field", "apply_level_field", "watershed_labels", "sphere_profile", "render_model",
    "cramer_rao_rms", "validate_volume", "visible_fraction_axes", "FLAG_CUT", "FLAG_OUTSIDE",
    "FLAG_POOR_FIT", "FLAG_ADDED", "FLAG_UNMODELLED", "PV_VARIANCE", "unmodelled_mask",
    "Fit", "Template", "model_width", "psf_sigma", "face_distance", "face_flags",
    "detect_chunked", "plan_slabs", "suppress_close", "PointSpread", "learn_profile",
    "fit_point_spread", "Container", "find_container", "resample_isotropic",
]
