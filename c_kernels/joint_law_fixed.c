/* The fixed-point (integer-only) variant jlq_* of joint_law.c. */
#define JL_FIXED 1
#include "joint_law.c"
