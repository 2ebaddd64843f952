/* The floating-point reference variant jlf_* of joint_law.c. */
#include "joint_law.c"
