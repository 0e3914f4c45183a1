/* Stand-ins for crazyflie-firmware's declarations that csrc/crazyflie/src/app_visplan.c uses,
 * written from the firmware's headers, so that the app compiles for the Cortex-M4F here: the
 * firmware itself is not installable on this machine (docs/onboard.md). */
#pragma once
#include <stdint.h>
typedef uint32_t TickType_t;
#define M2T(ms) ((TickType_t)(ms))
