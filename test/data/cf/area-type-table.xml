<?xml version="1.0"?>
<!-- Empty CF area type table (map.nc uses no area types), for cfchecks -a offline. -->
<area_type_table>
  <version_number>10</version_number>
  <date>2022-09-22</date>
  <entry id="sea"/>
</area_type_table>
