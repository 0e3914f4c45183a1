#pragma once
#include <stdbool.h>
#include <stdint.h>
typedef enum { modeDisable = 0, modeAbs, modeVelocity } stab_mode_t;
struct vec3_s { uint32_t timestamp; float x, y, z; };
typedef struct { uint32_t timestamp; float roll, pitch, yaw; } attitude_t;
typedef struct {
    uint32_t timestamp;
    attitude_t attitude;
    attitude_t attitudeRate;
    float thrust;
    struct vec3_s position;
    struct vec3_s velocity;
    struct vec3_s acceleration;
    bool velocity_body;
    struct { stab_mode_t x, y, z, roll, pitch, yaw, quat; } mode;
} setpoint_t;
void commanderSetSetpoint(setpoint_t *setpoint, int priority);
