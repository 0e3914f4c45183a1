#pragma once
#include <stdint.h>
#define PARAM_UINT8 0x08
#define PARAM_INT8 0x00
#define PARAM_RONLY 0x40
struct param_s { uint8_t type; const char *name; void *address; };
#define PARAM_GROUP_START(NAME) static const struct param_s params_##NAME[] __attribute__((used)) = {
#define PARAM_ADD(TYPE, NAME, ADDRESS) {TYPE, #NAME, (void *)(ADDRESS)},
#define PARAM_GROUP_STOP(NAME) {0, 0, 0}};
