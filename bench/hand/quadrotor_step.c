/*
 * Hand-written Algorithm 3 step for the quaternion attitude kinematics (paper, section
 * IV; specs/quadrotor_attitude.yaml), the baseline bench/step.py times the generated
 * quadrotor_attitude_controller_step against.
 *
 * Written the way a careful firmware engineer would: G(x) = 1/2 H(x) with H the signed
 * permutation of the quaternion below (the kinematics' sign in the last entry, see
 * docs/api.md section 5), and the 1/2 factors and R^-1 folded into constants:
 *
 *   e   = x - x_ref
 *   d   = G(x_o) R^-1 G(x_o)^T e = H(x_o) (W .* (H(x_o)^T e)),  W_k = 1/(4 R_k)
 *   lam = lam + mu d                              (descent sign of gdnmpc-gen docs/api.md section 5)
 *   u   = -R^-1 G(x)^T lam = -(V .* (H(x)^T lam)),     V_k = 1/(2 R_k)
 *
 * with x_o the previous measurement (the current one on the first call). It keeps the
 * generated step's contract so the comparison is like for like: a NULL or non-finite
 * input, or a non-finite result, returns non-zero and leaves the controller unchanged.
 *
 *   H(x) = [ -x1 -x2 -x3 ]      H^T e = [ -x1 e0 + x0 e1 + x3 e2 - x2 e3 ]
 *          [  x0 -x3  x2 ]              [ -x2 e0 - x3 e1 + x0 e2 + x1 e3 ]
 *          [  x3  x0 -x1 ]              [ -x3 e0 + x2 e1 - x1 e2 + x0 e3 ]
 *          [ -x2  x1  x0 ]
 *
 * C99, no allocation, no mutable globals.
 */
#include <math.h>

#include "quadrotor_step.h"

/* R = diag(10, 15, 20), mu = 200 (specs/quadrotor_attitude.yaml). */
#define HAND_MU 200.0
#define HAND_W0 (1.0 / 40.0)
#define HAND_W1 (1.0 / 60.0)
#define HAND_W2 (1.0 / 80.0)
#define HAND_V0 (1.0 / 20.0)
#define HAND_V1 (1.0 / 30.0)
#define HAND_V2 (1.0 / 40.0)


void quadrotor_hand_init(quadrotor_hand_t *c)
{
    int i;
    for (i = 0; i < 4; ++i) {
        c->lam[i] = 0.0;
        c->x_prev[i] = 0.0;
    }
    c->started = 0;
}

int quadrotor_hand_step(quadrotor_hand_t *c, const double x[4], const double x_ref[4], double u[3])
{
    const double *o;
    double e0, e1, e2, e3, v0, v1, v2, l0, l1, l2, l3, u0, u1, u2;
    if (!c || !x || !x_ref || !u
        || !isfinite(x[0]) || !isfinite(x[1]) || !isfinite(x[2]) || !isfinite(x[3])
        || !isfinite(x_ref[0]) || !isfinite(x_ref[1]) || !isfinite(x_ref[2]) || !isfinite(x_ref[3])) {
        return -1;
    }
    o = c->started ? c->x_prev : x;
    e0 = x[0] - x_ref[0];
    e1 = x[1] - x_ref[1];
    e2 = x[2] - x_ref[2];
    e3 = x[3] - x_ref[3];
    /* v = W .* H(x_o)^T e */
    v0 = HAND_W0 * (o[0] * e1 - o[1] * e0 + o[3] * e2 - o[2] * e3);
    v1 = HAND_W1 * (o[0] * e2 - o[2] * e0 - o[3] * e1 + o[1] * e3);
    v2 = HAND_W2 * (o[0] * e3 - o[3] * e0 + o[2] * e1 - o[1] * e2);
    /* lam += mu H(x_o) v */
    l0 = c->lam[0] + HAND_MU * (-o[1] * v0 - o[2] * v1 - o[3] * v2);
    l1 = c->lam[1] + HAND_MU * (o[0] * v0 - o[3] * v1 + o[2] * v2);
    l2 = c->lam[2] + HAND_MU * (o[3] * v0 + o[0] * v1 - o[1] * v2);
    l3 = c->lam[3] + HAND_MU * (-o[2] * v0 + o[1] * v1 + o[0] * v2);
    /* u = -V .* H(x)^T lam */
    u0 = HAND_V0 * (x[1] * l0 - x[0] * l1 - x[3] * l2 + x[2] * l3);
    u1 = HAND_V1 * (x[2] * l0 + x[3] * l1 - x[0] * l2 - x[1] * l3);
    u2 = HAND_V2 * (x[3] * l0 - x[2] * l1 + x[1] * l2 - x[0] * l3);
    if (!isfinite(l0) || !isfinite(l1) || !isfinite(l2) || !isfinite(l3)
        || !isfinite(u0) || !isfinite(u1) || !isfinite(u2)) {
        return -2;
    }
    c->lam[0] = l0;
    c->lam[1] = l1;
    c->lam[2] = l2;
    c->lam[3] = l3;
    c->x_prev[0] = x[0];
    c->x_prev[1] = x[1];
    c->x_prev[2] = x[2];
    c->x_prev[3] = x[3];
    c->started = 1;
    u[0] = u0;
    u[1] = u1;
    u[2] = u2;
    return 0;
}
