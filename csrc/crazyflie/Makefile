# The visplan field as a Crazyflie app (out-of-tree build of crazyflie-firmware):
#   make CRAZYFLIE_BASE=/path/to/crazyflie-firmware && make cload
# docs/onboard.md says how a scene reaches the app and what was checked without a vehicle.
CRAZYFLIE_BASE ?= ../../../crazyflie-firmware
OOT_CONFIG := $(PWD)/app-config
# The kernel's float build, as the host tests it in QEMU (csrc/onboard).
EXTRA_CFLAGS += -DVP_REAL_FLOAT -ffp-contract=off -I$(PWD)/..

include $(CRAZYFLIE_BASE)/tools/make/oot.mk
