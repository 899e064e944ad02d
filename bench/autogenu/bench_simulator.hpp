// Written for bench/compare_peers.py (gdnmpc-gen); not AutoGenU's. A drop-in for
// AutoGenU's include/cgmres/simulator/cgmres_simulator.hpp (the same
// cgmres::simulation signature, which the generated main.cpp calls): the same closed
// loop (the plant advanced by its Runge-Kutta-Gill integrator with the input of the
// previous update, then controlUpdate on the current state), each controlUpdate timed
// with steady_clock in ns, and no data files; prints key-value lines for the script.
// With -DBENCH_XREF="{...}" (a constant reference, one number per state) it also prints
// the largest max_i |x_i - x_ref_i| over the last 20 % of the run.
#ifndef BENCH_CGMRES_SIMULATOR_H
#define BENCH_CGMRES_SIMULATOR_H

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>
#include "nmpc_model.hpp"
#include "numerical_integrator.hpp"

namespace cgmres {

template <class NMPCSolver>
void simulation(NMPCSolver& nmpc, const double* initial_state_vec,
                const double start_time, const double end_time,
                const double sampling_period, const std::string /*save_dir*/,
                const std::string savefile_name) {
  NMPCModel model;
  NumericalIntegrator integrator;
  const int nx = model.dim_state(), nu = model.dim_control_input();
  std::vector<double> x(nx), xn(nx), u(nu);
  std::vector<double> dt, err, xerr;
  for (int i = 0; i < nx; ++i) x[i] = initial_state_vec[i];
  nmpc.initializeSolution(start_time, x.data());
  nmpc.getControlInput(u.data());
  const int steps = (int)((end_time - start_time) / sampling_period + 0.5);
  for (int k = 0; k < steps; ++k) {
    const double t = start_time + k * sampling_period;
    err.push_back(nmpc.getErrorNorm(t, x.data()));
    integrator.rungeKuttaGill(t, x.data(), u.data(), sampling_period, xn.data());
    const auto t0 = std::chrono::steady_clock::now();
    nmpc.controlUpdate(t, x.data(), sampling_period, u.data());
    const auto t1 = std::chrono::steady_clock::now();
    dt.push_back(std::chrono::duration<double, std::nano>(t1 - t0).count());
    x = xn;
#ifdef BENCH_XREF
    {
      static const double xr[] = BENCH_XREF;
      double e = 0.0;
      for (int i = 0; i < nx; ++i) e = std::max(e, std::fabs(x[i] - xr[i]));
      xerr.push_back(e);
    }
#endif
  }
  double mean = 0.0, err_last = 0.0;
  for (double v : dt) mean += v;
  mean /= dt.size();
  for (size_t k = (size_t)(0.8 * err.size()); k < err.size(); ++k) err_last = std::max(err_last, err[k]);
  std::vector<double> s(dt);
  std::sort(s.begin(), s.end());
  std::printf("model %s\nsteps %d\nTs %.17g\n", savefile_name.c_str(), steps, sampling_period);
  std::printf("mean_ns %.3f\nmedian_ns %.3f\nmax_ns %.3f\n", mean, s[s.size() / 2], s.back());
  std::printf("error_norm_median %.6g\nerror_norm_last20_max %.6g\n", err[err.size() / 2], err_last);
  if (!xerr.empty()) {
    double e = 0.0;
    for (size_t k = (size_t)(0.8 * xerr.size()); k < xerr.size(); ++k) e = std::max(e, xerr[k]);
    std::printf("x_err_last20_max %.6g\n", e);
  }
  std::printf("final_state");
  for (int i = 0; i < nx; ++i) std::printf(" %.17g", x[i]);
  std::printf("\n");
  bool finite = true;
  for (int i = 0; i < nx; ++i) finite = finite && std::isfinite(x[i]);
  std::printf("finite %d\n", finite ? 1 : 0);
}

}  // namespace cgmres

#endif  // BENCH_CGMRES_SIMULATOR_H
