/* MKL, which torch uses for the actor-critic's and the state VAE's matrix products, picks its kernels by CPU vendor
 * as well as by instruction set: on a non-Intel CPU its two vendor checks answer 0 and it takes a generic path, so a
 * record made on an Intel machine takes another course on an AMD one whatever MKL_ENABLE_INSTRUCTIONS says.
 * Preloaded, this library answers 1 to both and MKL takes its Intel path for the CPU's instruction set
 * (README, "Why a record does not reproduce"):
 *
 *   gcc -shared -fPIC -o /tmp/libmkl_intel_path.so benchmarks/mkl_intel_path.c
 *   LD_PRELOAD=/tmp/libmkl_intel_path.so python gsf_ppo_cartpole.py ...
 *
 * MKL_VERBOSE=1 prints the path in its first line: "Intel(R) Architecture processors" on an AMD EPYC without it,
 * "Intel(R) Advanced Vector Extensions 512 (Intel(R) AVX-512) ..." with it. Answering only the first check gives
 * "Intel(R) Architecture processors", only the second SSE2: both are needed. For reproducing records only. */
int mkl_serv_intel_cpu_true(void) { return 1; }
int mkl_serv_intel_cpu(void) { return 1; }
