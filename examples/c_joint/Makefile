# The example joint links the shipped fixed-point kernel and its wire cycle.
KERNEL ?= ../../c_kernels
CFLAGS ?= -O2 -std=c11 -Wall -Wextra -Werror -pedantic
c_joint: c_joint.c $(KERNEL)/joint_law_fixed.c $(KERNEL)/joint_wire.c
	$(CC) $(CFLAGS) -I$(KERNEL) -o $@ $^ -lm
clean:
	rm -f c_joint
