/* Hand-written Algorithm 3 step for the quaternion attitude kinematics: the baseline
 * bench/step.py times the generated step against (see quadrotor_step.c). */
#ifndef QUADROTOR_HAND_H
#define QUADROTOR_HAND_H

typedef struct {
    double lam[4];
    double x_prev[4];
    int started;
} quadrotor_hand_t;

void quadrotor_hand_init(quadrotor_hand_t *c);
int quadrotor_hand_step(quadrotor_hand_t *c, const double x[4], const double x_ref[4], double u[3]);

#endif
