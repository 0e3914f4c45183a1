/* The visplan field flown on the Crazyflie: a planner blob uploaded to the app's memory (the
 * cflib memory type MEM_TYPE_APP), the field's guarded input sent as a velocity setpoint at
 * 50 Hz while the parameter visplan.enable is 1.
 *
 * The state is the firmware's own estimate (the stateEstimate log group); yaw in rad. The blob
 * (visplan.kernel.planner_blob(..., numpy.float32)) is written in chunks from address 0; writing
 * its last byte opens it, and a blob that does not open keeps the app idle (visplan.status < 0).
 * docs/onboard.md lists what was checked without a vehicle. */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "FreeRTOS.h"
#include "app.h"
#include "commander.h"
#include "log.h"
#include "mem.h"
#include "param.h"
#include "task.h"

#include "visplan_kernel.h"

#define BLOB_MAX_BYTES (64 * 1024)
#define PERIOD_MS 20
#define SETPOINT_PRIORITY 3

static uint64_t blob_store[BLOB_MAX_BYTES / 8];
static uint32_t blob_size;
static vp_planner planner;
static vp_mission guard;
static uint8_t enable;
static int8_t status; /* 0 no blob, 1 ready, negative: vp_open's error */

static uint32_t blob_get_size(const uint8_t internal_id) {
    (void)internal_id;
    return BLOB_MAX_BYTES;
}

static bool blob_read(const uint8_t internal_id, const uint32_t address, const uint8_t length, uint8_t *buffer) {
    (void)internal_id;
    if (address + length > BLOB_MAX_BYTES) return false;
    memcpy(buffer, (const uint8_t *)blob_store + address, length);
    return true;
}

/* The first 16 bytes of a blob hold its size (header: magic, version, real size, n_ints, n_reals):
 * once the write reaching its end arrives, the planner is opened. */
static bool blob_write(const uint8_t internal_id, const uint32_t address, const uint8_t length, const uint8_t *buffer) {
    (void)internal_id;
    if (address + length > BLOB_MAX_BYTES) return false;
    enable = 0;
    status = 0;
    memcpy((uint8_t *)blob_store + address, buffer, length);
    const int32_t *head = (const int32_t *)blob_store;
    if (address + length < 24u || head[3] < 0 || head[4] < 0) return true;
    uint32_t ints_bytes = ((uint32_t)head[3] * 4u + 7u) & ~7u;
    blob_size = ints_bytes + (uint32_t)head[4] * (uint32_t)sizeof(vp_real);
    if (blob_size <= BLOB_MAX_BYTES && address + length == blob_size) {
        int code = vp_open(blob_store, blob_size, &planner);
        status = code == VP_OK ? 1 : (int8_t)code;
        vp_reset_guard(&guard);
    }
    return true;
}

static const MemoryHandlerDef_t blob_memory = {
    .type = MEM_TYPE_APP,
    .getSize = blob_get_size,
    .read = blob_read,
    .write = blob_write,
};

void appMain(void) {
    memoryRegisterHandler(&blob_memory);
    memset(&guard, 0, sizeof guard);
    guard.dt_s = (vp_real)PERIOD_MS / 1000.0f;
    guard.max_halvings = 12;
    guard.guard_bound = 1;
    vp_reset_guard(&guard);
    logVarId_t id_x = logGetVarId("stateEstimate", "x");
    logVarId_t id_y = logGetVarId("stateEstimate", "y");
    logVarId_t id_z = logGetVarId("stateEstimate", "z");
    logVarId_t id_yaw = logGetVarId("stateEstimate", "yaw");
    setpoint_t setpoint;
    TickType_t wake = xTaskGetTickCount();
    for (;;) {
        vTaskDelayUntil(&wake, M2T(PERIOD_MS));
        if (!enable || status != 1) continue;
        /* stateEstimate.yaw is in degrees. */
        vp_real y[4] = {logGetFloat(id_x), logGetFloat(id_y), logGetFloat(id_z),
                        logGetFloat(id_yaw) * (vp_real)(3.14159265358979 / 180.0)};
        vp_real w[4], kept[4];
        vp_velocity(&planner, y, w);
        vp_guard(&planner, &guard, y, w, kept);
        memset(&setpoint, 0, sizeof setpoint);
        setpoint.mode.x = modeVelocity;
        setpoint.mode.y = modeVelocity;
        setpoint.mode.z = modeVelocity;
        setpoint.mode.yaw = modeVelocity;
        setpoint.velocity.x = kept[0];
        setpoint.velocity.y = kept[1];
        setpoint.velocity.z = kept[2];
        setpoint.attitudeRate.yaw = kept[3] * (vp_real)(180.0 / 3.14159265358979);
        setpoint.velocity_body = false;
        commanderSetSetpoint(&setpoint, SETPOINT_PRIORITY);
    }
}

PARAM_GROUP_START(visplan)
PARAM_ADD(PARAM_UINT8, enable, &enable)
PARAM_ADD(PARAM_INT8 | PARAM_RONLY, status, &status)
PARAM_GROUP_STOP(visplan)
