// Which instruction set a translation unit was compiled for, readable from Python: each
// source of the native library defines one probe, jaxstab_isa_<unit>(), returning 1 where
// the compiler targeted AVX2 + FMA and 0 otherwise. tests/test_native.py checks that every
// unit of each library agrees with the library's name (setup.py builds the same sources twice,
// portable and AVX2, and a build that mixed their objects would pass every other test).
#ifndef JAXSTAB_ISA_PROBE_H_
#define JAXSTAB_ISA_PROBE_H_

#if defined(__AVX2__) && defined(__FMA__)
#define JAXSTAB_ISA_LEVEL 1
#else
#define JAXSTAB_ISA_LEVEL 0
#endif

#define JAXSTAB_ISA_PROBE(unit) \
  extern "C" __attribute__((visibility("default"))) int jaxstab_isa_##unit() { return JAXSTAB_ISA_LEVEL; }

#endif  // JAXSTAB_ISA_PROBE_H_
