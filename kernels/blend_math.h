/* blend_math.h -- the blend's per-splat arithmetic, written once for both layouts.
 *
 * The scalar kernels (blend_fwd, blend_bwd: GPUs, one pixel at a time) and the lane kernels
 * (blend_fwd_vec, blend_bwd_vec: CPUs, a tile row as one float16, lane = column) apply the
 * same update to each (splat, pixel) pair. Every formula of that update is a macro here,
 * over operands that are float (one pixel) or float16 (one row): OpenCL's arithmetic is the
 * same on both, with scalars broadcast, so one text serves both layouts and they cannot
 * drift. The kernels keep only what the layouts do differently: which pixels take part
 * (branches in the scalar kernels, lane masks and select in the lane kernels) and how the
 * backward divides by 1 - alpha (below). Macros, not functions: OpenCL C 1.2 has no
 * overloading, and macros leave PoCL's code exactly as written inline (no call, no
 * out-of-line builtin; see README "How the CPU path is fast").
 *
 * Operands are evaluated in the order written; with FP_CONTRACT OFF (common.h) each kernel
 * rounds every operation of these expressions alike, so the forward and backward passes make
 * the same decisions. Needs common.h (ALPHA_MAX, GSLOT_*).
 */
#ifndef GAVATAR_BLEND_MATH_H
#define GAVATAR_BLEND_MATH_H

/* -- forward, front to back --------------------------------------------------------------
 * Over pixels of transmittance T, a splat of alpha leaves T (1 - alpha) behind it; the
 * pixel stops without blending where that falls below T_MIN. Otherwise the splat adds its
 * colour with weight alpha T. */
#define FWD_T_AFTER(T, alpha) ((T) * (1.f - (alpha)))
#define FWD_WEIGHT(T, alpha) ((alpha) * (T))
#define FWD_ADD(C, c, w) ((C) + (c) * (w))

/* -- backward, back to front --------------------------------------------------------------
 * Division by 1 - alpha recovers the transmittance in front of a splat (T / (1 - alpha))
 * and gives final_T's term of dL/dalpha. The scalar kernels divide; the lane kernels take
 * one reciprocal per row and multiply (one division serves both uses). This is the one
 * place the layouts' arithmetic differs, by design. */
#define BWD_OVER_1MA(x, alpha) ((x) / (1.f - (alpha)))   /* scalar kernels */
#define BWD_RECIP_1MA(alpha) (1.f / (1.f - (alpha)))     /* lane kernels: then x * inv */

/* The colour of everything behind the splat, updated from the splat just behind it (alpha
 * a_prev, colour c_prev): acc = a_prev c_prev + (1 - a_prev) acc, per channel. */
#define BWD_BEHIND(acc, a_prev, c_prev) ((a_prev) * (c_prev) + (1.f - (a_prev)) * (acc))

/* dL/dalpha of the splat at a pixel: its colour against the colour behind it, times the
 * transmittance T in front of it, plus final_T's term fin_term * bgdot (fin_term =
 * -final_T / (1 - alpha); bgdot = bg . dL/dimage + dL/dfinal_T: final_T enters the image
 * through T bg and is an output itself). */
#define BWD_DL_DALPHA(col, acc_r, acc_g, acc_b, dr, dg, db, T, fin_term, bgdot)            \
    ((((col).x - (acc_r)) * (dr) + ((col).y - (acc_g)) * (dg) + ((col).z - (acc_b)) * (db)) \
     * (T) + (fin_term) * (bgdot))

/* bg . dL/dimage + dL/dfinal_T at a pixel: what final_T's term of dL/dalpha multiplies. */
#define BWD_BGDOT(bg_r, bg_g, bg_b, dr, dg, db, dfinal_T) \
    ((bg_r) * (dr) + (bg_g) * (dg) + (bg_b) * (db) + (dfinal_T))

/* With EXACT_ALPHA_GRAD, no gradient where alpha = o G was capped at ALPHA_MAX. */
#define BWD_CAPPED(o, G) ((o) * (G) > ALPHA_MAX)

/* dL/dcolour of the splat at a pixel (weight wgt = alpha T), added into g[GSLOT_COLOR_*]. */
#define BWD_ADD_COLOR_GRAD(g, wgt, dr, dg, db)   \
    do {                                         \
        (g)[GSLOT_COLOR_R] += (wgt) * (dr);      \
        (g)[GSLOT_COLOR_G] += (wgt) * (dg);      \
        (g)[GSLOT_COLOR_B] += (wgt) * (db);      \
    } while (0)

/* dL/dopacity, dL/dmean2d and dL/dconic of the splat at a pixel, added into g[GSLOT_*],
 * from dL/dalpha: alpha = o G, G = exp(power), power = -0.5 (a dx^2 + c dy^2) - b dx dy,
 * (dx, dy) = mean - pixel (the conic's b enters once: true partial derivatives). L is the
 * operands' type (float or float16). */
#define BWD_ADD_GEOM_GRAD(L, g, G, dL_da, o, dx, dy, con)                           \
    do {                                                                            \
        (g)[GSLOT_OPACITY] += (G) * (dL_da);                                        \
        L dL_dG_ = (o) * (dL_da);                                                   \
        L gdx_ = (G) * (dx), gdy_ = (G) * (dy);                                     \
        (g)[GSLOT_MEAN2D_X] += dL_dG_ * (-gdx_ * (con).x - gdy_ * (con).y);         \
        (g)[GSLOT_MEAN2D_Y] += dL_dG_ * (-gdy_ * (con).z - gdx_ * (con).y);         \
        (g)[GSLOT_CONIC_A] += -0.5f * gdx_ * (dx) * dL_dG_;                         \
        (g)[GSLOT_CONIC_B] += -gdx_ * (dy) * dL_dG_;                                \
        (g)[GSLOT_CONIC_C] += -0.5f * gdy_ * (dy) * dL_dG_;                         \
    } while (0)

#endif
