/* The kernel's one source, compiled into the app (the firmware's Kbuild builds what lies here). */
#include "../../visplan_kernel.c"
