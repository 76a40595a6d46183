# examples/firmware-c: `make` builds etb_client, `make clean` removes what it built.
#
#   make                          # ./etb_client, from etb_client.c, etb_logic.c and generated/etcs.c
#   make BUILD=/tmp/etb           # everything into another folder (the sources may be read-only)
#   make CFLAGS='-O2 -Wall -Wextra -Werror'
#
# generated/etcs.h and etcs.c come from the bus contract: `cantools generate_c_source` on
# dbc/etcs.dbc (pip install cantools). Generated files newer than the DBC are kept.

HERE := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
BUILD ?= $(HERE)
DBC ?= $(abspath $(HERE)/../../dbc/etcs.dbc)
CANTOOLS ?= cantools
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra
LDLIBS ?= -lm

GENERATED := $(BUILD)/generated
BINARY := $(BUILD)/etb_client
SOURCES := $(HERE)/etb_client.c $(HERE)/etb_logic.c $(GENERATED)/etcs.c
HEADERS := $(HERE)/etb_logic.h $(GENERATED)/etcs.h

.PHONY: all clean
all: $(BINARY)

$(BINARY): $(SOURCES) $(HEADERS)
	$(CC) $(CFLAGS) -std=gnu99 -I$(HERE) -I$(GENERATED) -o $@ $(SOURCES) $(LDFLAGS) $(LDLIBS)

$(GENERATED)/etcs.c $(GENERATED)/etcs.h &: $(DBC)
	mkdir -p $(GENERATED)
	$(CANTOOLS) generate_c_source $(DBC) --output-directory $(GENERATED)

clean:
	rm -f $(BINARY)
	rm -rf $(GENERATED)
