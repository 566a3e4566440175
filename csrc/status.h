// The status codes of every native kernel (the grasp LP, the contact SOCP and pyramid LP),
// the numbers of jaxstab.Status (jaxstab/solvers/status.py, which says what each means).
// tests/test_status_codes.py reads this enum and checks it against the Python one, name
// for name (kMaxIterations: MAX_ITERATIONS) and value for value, so neither can change
// alone. kCertified and kSkipped are set only on the Python side (certification, the
// exact references); no kernel returns them.

#ifndef JAXSTAB_STATUS_H_
#define JAXSTAB_STATUS_H_

#include <cstdint>

namespace jaxstab {

enum Status : int32_t {
  kConverged = 0,
  kMaxIterations = 1,
  kRankDeficient = 2,
  kInfeasible = 3,
  kInvalidInput = 4,
  kNumericalError = 5,
  kCertified = 6,
  kSkipped = -1,
};

}  // namespace jaxstab

#endif  // JAXSTAB_STATUS_H_
