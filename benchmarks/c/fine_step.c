/* Reference: the fine-step loop of mmctl in plain C, for the four-tank example with the
 * paper's disturbance (issue: speed). Same arithmetic as mmctl/core/kernel.py: sliding
 * variable (5), unit-vector ISM (6), exact-ZOH update with the active model, the paper's
 * phi(t) evaluated in the loop, the run metrics, one step in REC recorded.
 * Compiled with -DSTATE_PHI, phi depends on the state as in the "state" case of
 * bench_fine_step.py (issue 13): phi_1 += 0.5 ||x|| cos t, phi_2 -= 0.5 x_3, evaluated at
 * every step (natively here, by mmctl's stack machine there).
 * The model data come from params.h, written by benchmarks/bench_fine_step.py.
 * Usage: fine_step STEPS  -> prints "ns_per_step checksum". */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "params.h" /* N, NX, NU, TAU, GAIN, OFFSET, BMAX, REC, SWITCH_EVERY, AD, BD, BP, X0, U0 */

#ifndef CLOCK_ID
#define CLOCK_ID CLOCK_MONOTONIC /* -DCLOCK_ID=CLOCK_PROCESS_CPUTIME_ID: CPU time */
#endif

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_ID, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv) {
    long steps = argc > 1 ? atol(argv[1]) : 1000000;
    double x[NX], xn[NX], s[NU], v[NU], iu0[NU] = {0};
    long nrec = steps / REC + 1;
    double *rec = malloc(sizeof(double) * nrec * (NX + 2 * NU));
    for (int k = 0; k < NX; k++) x[k] = X0[k];
    double ise = 0, smax = 0;
    int models[4] = {0, 2, 1, 3};
    long r = 0;
    double t0 = now();
    for (long i = 0; i < steps; i++) {
        double t = i * TAU;
        int a = models[(long)(t / SWITCH_EVERY) % 4];
        double phi0 = 0.2 * sin(M_PI / 8 * cos(3 * M_PI * t) + M_PI / 7 * sin(5 * M_PI * t) + 0.04);
        double phi1 = -0.2 * cos(M_PI / 8 * cos(4 * M_PI * t) + M_PI / 9 * cos(3 * M_PI * t) - 0.03);
#ifdef STATE_PHI
        {
            double nx = 0;
            for (int k = 0; k < NX; k++) nx += x[k] * x[k];
            phi0 += 0.5 * sqrt(nx) * cos(t);
            phi1 -= 0.5 * x[2];
        }
#endif
        double ss = 0, xx = 0;
        for (int q = 0; q < NU; q++) {
            double sq = -iu0[q];
            for (int k = 0; k < NX; k++) sq += BP[q][k] * (x[k] - X0[k]);
            s[q] = sq;
            ss += sq * sq;
            if (fabs(sq) > smax) smax = fabs(sq);
        }
        for (int k = 0; k < NX; k++) xx += x[k] * x[k];
        ise += xx * TAU;
        double coef = 0;
        if (ss > 0) {
            double beta = GAIN * sqrt(xx) + OFFSET;
            if (beta > BMAX) beta = BMAX;
            coef = -beta / sqrt(ss);
        }
        v[0] = U0[0] + coef * s[0] + phi0;
        v[1] = U0[1] + coef * s[1] + phi1;
        if (i % REC == 0) {
            double *row = rec + r * (NX + 2 * NU);
            for (int k = 0; k < NX; k++) row[k] = x[k];
            for (int q = 0; q < NU; q++) { row[NX + q] = s[q]; row[NX + NU + q] = coef * s[q]; }
            r++;
        }
        for (int q = 0; q < NX; q++) {
            double acc = 0;
            for (int k = 0; k < NX; k++) acc += AD[a][q][k] * x[k];
            for (int k = 0; k < NU; k++) acc += BD[a][q][k] * v[k];
            xn[q] = acc;
        }
        for (int q = 0; q < NX; q++) x[q] = xn[q];
        for (int q = 0; q < NU; q++) iu0[q] += U0[q] * TAU;
    }
    double el = now() - t0;
    printf("%.3f %.17g\n", 1e9 * el / steps, ise + smax + rec[(r - 1) * (NX + 2 * NU)]);
    free(rec);
    return 0;
}
