# Bare-metal Cortex-M4F build of the integration example (QEMU mps2-an386).
#   make GEN=<dir with chua_ismpc.c/.h> BUILD=<out dir>      then      make run
# GEN must hold a single-precision rendering: ismpc-gen render generated/chua --precision single
ROOT  ?= ../..
GEN   ?= $(BUILD)/gen/c
BUILD ?= build
FW    := $(ROOT)/templates/firmware
CC    := arm-none-eabi-gcc
ARCH  := -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard
WARN  := -std=c99 -pedantic -Wall -Wextra -Werror -Wconversion -Wshadow -Wdouble-promotion \
         -Wmissing-prototypes
CFLAGS := $(ARCH) $(WARN) -O2 -ffunction-sections -fdata-sections -I$(GEN)
LDFLAGS := $(ARCH) --specs=nano.specs --specs=rdimon.specs -nostartfiles -u _printf_float \
           -T $(FW)/mps2_an386.ld -Wl,--gc-sections

$(BUILD)/firmware.elf: main.c $(GEN)/chua_ismpc.c $(GEN)/chua_ismpc.h | $(BUILD)
	$(CC) $(CFLAGS) -c $(GEN)/chua_ismpc.c -o $(BUILD)/chua_ismpc.o
	$(CC) $(CFLAGS) -c main.c -o $(BUILD)/main.o
	$(CC) $(ARCH) -std=c99 -O2 -c $(FW)/startup_mps2_an386.c -o $(BUILD)/startup.o
	$(CC) $(LDFLAGS) $(BUILD)/startup.o $(BUILD)/main.o $(BUILD)/chua_ismpc.o -lm -o $@

$(BUILD):
	mkdir -p $@

run: $(BUILD)/firmware.elf
	qemu-system-arm -M mps2-an386 -cpu cortex-m4 -semihosting -nographic -monitor none \
	    -serial none -kernel $<

.PHONY: run
