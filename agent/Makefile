# khepera-agent: the Khepera IV agent (protocol revision 2; revision 1 with --protocol 1). See docs/real-robot.md.
#
#   make              host build against the fake board (agent/fake), build/khepera-agent
#   make asan         the same with -fsanitize=address,undefined, build/khepera-agent-asan
#   make cross        the robot build with K-Team's cross toolchain (see below): build/arm/khepera-agent
#   make clean
#
# Cross build (cannot run on this machine), with K-Team's Khepera IV development environment:
# the Poky SDK (default TOOL_DIR=/opt/poky/1.8: arm-poky-linux-gnueabi-gcc, sysroot
# cortexa8hf-vfp-neon-poky-linux-gnueabi) and libkhepera built with its own `make all`
# (KTEAM_HOME, its build-khepera-$(KTEAM_KERNEL_VERSION)/{include,lib}). The variable names are those of
# K-Team's template Makefile (TOOL_DIR, KTEAM_HOME, KTEAM_KERNEL_VERSION, INCPATH, LIBPATH):
#   make cross KTEAM_HOME=~/khepera4_development/libkhepera-2.1 KTEAM_KERNEL_VERSION=3.18.18-custom
# or give INCPATH (the directory holding khepera/khepera.h) and LIBPATH (libkhepera.a/.so)
# directly. Older "light tools" SDKs (/usr/local/khepera4-yocto) put the compiler elsewhere:
#   make cross TOOL_DIR= CROSS_PATH=/usr/local/khepera4-yocto/build/tmp/sysroots/i686-linux/usr/bin/armv7a-vfp-neon-poky-linux-gnueabi INCPATH=... LIBPATH=...
# CROSS_CC=... picks another compiler name (e.g. arm-angstrom-linux-gnueabi-gcc). Details:
# docs/real-robot.md.

CC ?= cc
CSTD := -std=c99
WARN := -Wall -Wextra -Wshadow -Wstrict-prototypes
CFLAGS ?= -O2 -g
SAN := -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined

BUILD := build
SRC := khepera_agent.c
FAKE_SRC := fake/fake_kh4.c
FAKE_INC := -Ifake/include
HDRS := $(wildcard fake/include/khepera/*.h)

TOOL_DIR ?= /opt/poky/1.8
SDKTARGETSYSROOT ?= $(TOOL_DIR)/sysroots/cortexa8hf-vfp-neon-poky-linux-gnueabi
CROSS_PATH ?= $(TOOL_DIR)/sysroots/i686-pokysdk-linux/usr/bin/arm-poky-linux-gnueabi
CROSS_CC ?= arm-poky-linux-gnueabi-gcc
KTEAM_HOME ?= $(HOME)/khepera4_development/libkhepera-2.1
KTEAM_KERNEL_VERSION ?= 3.18.18-custom
INCPATH ?= $(KTEAM_HOME)/build-khepera-$(KTEAM_KERNEL_VERSION)/include
LIBPATH ?= $(KTEAM_HOME)/build-khepera-$(KTEAM_KERNEL_VERSION)/lib
CROSS_CFLAGS ?= -O2 -march=armv7-a -mfloat-abi=hard -mfpu=neon -mtune=cortex-a8 \
  $(if $(wildcard $(SDKTARGETSYSROOT)),--sysroot=$(SDKTARGETSYSROOT))
# libkhepera's headers (camera, sockets, ...) are built by K-Team with -std=gnu99; the agent's own
# code is C99 either way (the host build checks it with -std=c99)
CROSS_CSTD ?= -std=gnu99
CROSS_ENV := PATH="$(CROSS_PATH):$$PATH"

.PHONY: all asan cross clean

all: $(BUILD)/khepera-agent

asan: $(BUILD)/khepera-agent-asan

$(BUILD)/khepera-agent: $(SRC) $(FAKE_SRC) $(HDRS) Makefile
	@mkdir -p $(BUILD)
	$(CC) $(CSTD) $(WARN) $(CFLAGS) $(FAKE_INC) -o $@ $(SRC) $(FAKE_SRC) -lm -pthread

$(BUILD)/khepera-agent-asan: $(SRC) $(FAKE_SRC) $(HDRS) Makefile
	@mkdir -p $(BUILD)
	$(CC) $(CSTD) $(WARN) -O1 -g $(SAN) $(FAKE_INC) -o $@ $(SRC) $(FAKE_SRC) -lm -pthread

cross: $(SRC)
	@$(CROSS_ENV) command -v $(CROSS_CC) >/dev/null 2>&1 || { echo "make cross: $(CROSS_CC) not found in $(CROSS_PATH) or on PATH (K-Team's toolchain, see docs/real-robot.md)"; exit 1; }
	@test -f "$(INCPATH)/khepera/khepera.h" || { echo "make cross: no khepera/khepera.h in INCPATH=$(INCPATH)"; exit 1; }
	@mkdir -p $(BUILD)/arm
	$(CROSS_ENV) $(CROSS_CC) $(CROSS_CSTD) $(WARN) $(CROSS_CFLAGS) -I$(INCPATH) -o $(BUILD)/arm/khepera-agent \
	  $(SRC) -L$(LIBPATH) -lkhepera -lpthread -lrt -lm

clean:
	rm -rf $(BUILD)
